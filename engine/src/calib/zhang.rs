//! Planar (checkerboard) camera calibration after Zhang, and stereo extrinsics from board pairs.
//!
//! 1. Per view, the board-to-image homography: normalised DLT (Hartley normalisation of both point
//!    sets, smallest eigenvector of `A^T A`), then Levenberg-Marquardt on the image residuals
//!    ([`homography`]).
//! 2. Zhang's closed form for `K` with zero skew: every homography gives two linear constraints on
//!    `B = K^-T K^-1` ([`zhang_intrinsics`]); pixel coordinates are first scaled and centred so the
//!    system is well conditioned. Each view's pose follows from `K^-1 H` ([`pose_from_homography`]).
//! 3. Levenberg-Marquardt over `fx, fy, cx, cy, k1, k2, p1, p2, k3` and every view's pose (dense normal
//!    equations: 9 + 6 x views unknowns), with the analytic Jacobians of
//!    [`crate::camera::jacobian::project_with_jacobian`]. [`ZhangOptions`] can fix the aspect ratio
//!    (`fx = fy`), `k3` or the tangential terms, like OpenCV's `CALIB_FIX_*` flags.
//! 4. The RMS is OpenCV's `calibrateCamera` return value: `sqrt(sum of squared residual norms / number
//!    of points)`; per view likewise. A view far worse than the rest ([`ZhangOptions::outlier_factor`]
//!    times the median and above [`ZhangOptions::outlier_min_px`]) is dropped, with the reason, and the
//!    rest re-solved.
//!
//! [`calibrate_stereo`] holds both cameras' intrinsics fixed (OpenCV's `CALIB_FIX_INTRINSIC`) and
//! solves the right-from-left pose and every pair's board pose.
//!
//! Board points: corner `k = r * cols + c` of the detector's labelling is at `(c s, r s, 0)` for square
//! size `s` (OpenCV's convention), so poses are `camera_from_board` and translations are in metres.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
};

use super::board::{detect_corners_with, BoardError, BoardOptions};
use crate::camera::jacobian::{project_with_jacobian, so3_exp};
use crate::camera::{CameraFromWorld, Distortion, Intrinsics};
use crate::image::GrayImage;

/// Fewest usable views for a calibration (Zhang: two constraints per view on five unknowns of `B`;
/// three views leave one to spare).
pub const MIN_VIEWS: usize = 3;

/// The detected corners of one image.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardObservation {
    /// Image size (width, height), pixels.
    pub image_size: (u32, u32),
    /// Inner corners in the detector's labelling (row-major, `cols` per row), pixels.
    pub corners: Vec<Point2<f64>>,
}

/// One view handed to the calibration: the corners, or why the board was not found (kept so that the
/// result can list the view as rejected with that reason).
pub type BoardView = Result<BoardObservation, BoardError>;

/// Detect the board in an image (default [`BoardOptions`]) and package the result as a [`BoardView`].
pub fn observe(image: &GrayImage, pattern: (usize, usize)) -> BoardView {
    observe_with(image, pattern, &BoardOptions::default())
}

/// [`observe`] with explicit detector options.
pub fn observe_with(image: &GrayImage, pattern: (usize, usize), opts: &BoardOptions) -> BoardView {
    let corners = detect_corners_with(image, pattern, opts)?;
    Ok(BoardObservation { image_size: (image.width as u32, image.height as u32), corners })
}

/// Options of [`calibrate_board`]. The defaults are OpenCV's `flags = 0` model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZhangOptions {
    /// Hold `fx = fy` (OpenCV `CALIB_FIX_ASPECT_RATIO` with no initial guess).
    pub fix_aspect_ratio: bool,
    /// Hold `k3 = 0` (OpenCV `CALIB_FIX_K3`).
    pub fix_k3: bool,
    /// Hold `p1 = p2 = 0` (OpenCV `CALIB_ZERO_TANGENT_DIST`).
    pub fix_tangential: bool,
    /// Levenberg-Marquardt iteration limit.
    pub max_iterations: usize,
    /// A view is an outlier when its RMS exceeds this many times the median view RMS ...
    pub outlier_factor: f64,
    /// ... and this many pixels.
    pub outlier_min_px: f64,
}

impl Default for ZhangOptions {
    /// OpenCV's default model; a view is dropped above 8x the median RMS and 2 px. A mislabelled or
    /// mis-detected board shows errors of many pixels, while a merely blurred or steep view stays near
    /// 1 px (OpenCV's left02: 1.2 px against a median of 0.2 px, 6x; it must stay).
    fn default() -> Self {
        ZhangOptions {
            fix_aspect_ratio: false,
            fix_k3: false,
            fix_tangential: false,
            max_iterations: 200,
            outlier_factor: 8.0,
            outlier_min_px: 2.0,
        }
    }
}

/// Why a view was left out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The detector did not find the board.
    #[error("{0}")]
    NotFound(BoardError),
    /// The view has the wrong number of corners.
    #[error("{got} corners, expected {expected} for the pattern")]
    CornerCount {
        /// Corners given.
        got: usize,
        /// `cols * rows`.
        expected: usize,
    },
    /// The view's image size differs from the first usable view's.
    #[error("image is {got:?}, the other views are {expected:?}")]
    ImageSize {
        /// This view's size.
        got: (u32, u32),
        /// The calibration's size.
        expected: (u32, u32),
    },
    /// No homography or pose could be fitted (degenerate or non-finite corners), or the other image of a
    /// stereo pair has no board.
    #[error("degenerate or missing corners: no homography or pose")]
    Degenerate,
    /// Reprojection error far above the other views.
    #[error("per-view RMS {rms_px:.3} px is more than {factor}x the median {median_px:.3} px")]
    Outlier {
        /// This view's RMS.
        rms_px: f64,
        /// Median over the views.
        median_px: f64,
        /// The factor used.
        factor: f64,
    },
}

/// Errors of the calibration as a whole.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    /// Too few views survived.
    #[error("{usable} usable board views, at least {needed} needed; rejected: {reasons}")]
    TooFewViews {
        /// Views left.
        usable: usize,
        /// Views needed.
        needed: usize,
        /// The rejections, `index: reason; ...`.
        reasons: String,
    },
    /// The closed-form solution failed (the views do not constrain the camera, e.g. all parallel).
    #[error("degenerate views: {0}; tilt the board differently between views")]
    Degenerate(String),
    /// Inputs that do not fit together.
    #[error("invalid input: {0}")]
    Invalid(String),
}

/// The result of [`calibrate_board`].
#[derive(Debug, Clone, PartialEq)]
pub struct BoardCalibration {
    /// Image size (width, height), pixels.
    pub image_size: (u32, u32),
    /// Pinhole intrinsics (skew 0).
    pub intrinsics: Intrinsics,
    /// Lens distortion.
    pub distortion: Distortion,
    /// OpenCV's RMS: `sqrt(sum of squared residual norms / number of points)`, pixels.
    pub rms_px: f64,
    /// RMS of each used view, in the order of `views_used`.
    pub per_view_rms_px: Vec<f64>,
    /// `camera_from_board` of each used view, in the order of `views_used`.
    pub view_poses: Vec<CameraFromWorld>,
    /// Indices (into the input) of the views used.
    pub views_used: Vec<usize>,
    /// Indices of the views left out, with the reason.
    pub views_rejected: Vec<(usize, Rejection)>,
}

/// The board's corner positions in its own frame: corner `r * cols + c` at `(c s, r s, 0)`.
pub fn board_points(pattern: (usize, usize), square_m: f64) -> Vec<Point3<f64>> {
    let (cols, rows) = pattern;
    (0..rows).flat_map(|r| (0..cols).map(move |c| Point3::new(c as f64 * square_m, r as f64 * square_m, 0.0))).collect()
}

/// Similarity normalising points to centroid 0 and mean distance sqrt(2) (Hartley).
fn normaliser(pts: &[Vector2<f64>]) -> Matrix3<f64> {
    let n = pts.len().max(1) as f64;
    let c = pts.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let md = pts.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    let s = if md > 1e-15 { std::f64::consts::SQRT_2 / md } else { 1.0 };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

fn apply_h(h: &Matrix3<f64>, p: &Vector2<f64>) -> Option<Vector2<f64>> {
    let w = h[(2, 0)] * p.x + h[(2, 1)] * p.y + h[(2, 2)];
    if w.abs() < 1e-15 {
        return None;
    }
    Some(Vector2::new(
        (h[(0, 0)] * p.x + h[(0, 1)] * p.y + h[(0, 2)]) / w,
        (h[(1, 0)] * p.x + h[(1, 1)] * p.y + h[(1, 2)]) / w,
    ))
}

/// Normalised DLT homography `image ~ H plane` from >= 4 correspondences.
pub fn homography_dlt(plane: &[Vector2<f64>], image: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if plane.len() < 4 || plane.len() != image.len() {
        return None;
    }
    let (tp, ti) = (normaliser(plane), normaliser(image));
    let mut ata = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    for (p, q) in plane.iter().zip(image) {
        let a = apply_h(&tp, p)?;
        let b = apply_h(&ti, q)?;
        let r1 = nalgebra::SVector::<f64, 9>::from_column_slice(&[
            -a.x,
            -a.y,
            -1.0,
            0.0,
            0.0,
            0.0,
            b.x * a.x,
            b.x * a.y,
            b.x,
        ]);
        let r2 = nalgebra::SVector::<f64, 9>::from_column_slice(&[
            0.0,
            0.0,
            0.0,
            -a.x,
            -a.y,
            -1.0,
            b.y * a.x,
            b.y * a.y,
            b.y,
        ]);
        ata += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eig.eigenvectors.column(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let h = ti.try_inverse()? * hn * tp;
    let s = h.norm();
    if !(s.is_finite() && s > 0.0) {
        return None;
    }
    Some(h / s)
}

/// Homography by normalised DLT, refined by Levenberg-Marquardt on the image-space residuals.
pub fn homography(plane: &[Vector2<f64>], image: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let h0 = homography_dlt(plane, image)?;
    let eval = |h: &Matrix3<f64>| -> Option<(DVector<f64>, DMatrix<f64>)> {
        let n = plane.len();
        let mut r = DVector::zeros(2 * n);
        let mut j = DMatrix::zeros(2 * n, 9);
        for (k, (p, q)) in plane.iter().zip(image).enumerate() {
            let x = [p.x, p.y, 1.0];
            let w = h[(2, 0)] * x[0] + h[(2, 1)] * x[1] + h[(2, 2)];
            if w.abs() < 1e-15 {
                return None;
            }
            let u = (h[(0, 0)] * x[0] + h[(0, 1)] * x[1] + h[(0, 2)]) / w;
            let v = (h[(1, 0)] * x[0] + h[(1, 1)] * x[1] + h[(1, 2)]) / w;
            r[2 * k] = u - q.x;
            r[2 * k + 1] = v - q.y;
            for c in 0..3 {
                j[(2 * k, c)] = x[c] / w;
                j[(2 * k, 6 + c)] = -u * x[c] / w;
                j[(2 * k + 1, 3 + c)] = x[c] / w;
                j[(2 * k + 1, 6 + c)] = -v * x[c] / w;
            }
        }
        Some((r, j))
    };
    let apply = |h: &Matrix3<f64>, d: &DVector<f64>| {
        let mut out = *h;
        for k in 0..9 {
            out[(k / 3, k % 3)] += d[k];
        }
        out / out.norm()
    };
    let (h, _) = levenberg_marquardt(h0, &eval, &apply, 20);
    Some(h)
}

/// Zhang's closed form for `K` (zero skew) from >= 3 plane-to-pixel homographies of one camera.
pub fn zhang_intrinsics(homographies: &[Matrix3<f64>], image_size: (u32, u32)) -> Option<Intrinsics> {
    if homographies.len() < 2 {
        return None;
    }
    // Condition: pixels -> centred, scaled coordinates (a similarity keeps K upper triangular, skew 0).
    let s = 0.5 * (f64::from(image_size.0) + f64::from(image_size.1));
    let (c0x, c0y) = (0.5 * (f64::from(image_size.0) - 1.0), 0.5 * (f64::from(image_size.1) - 1.0));
    let n = Matrix3::new(1.0 / s, 0.0, -c0x / s, 0.0, 1.0 / s, -c0y / s, 0.0, 0.0, 1.0);
    // b = (B11, B22, B13, B23, B33); B12 = 0 for zero skew.
    let v = |h: &Matrix3<f64>, i: usize, j: usize| {
        let (hi, hj) = (h.column(i), h.column(j));
        nalgebra::SVector::<f64, 5>::new(
            hi[0] * hj[0],
            hi[1] * hj[1],
            hi[2] * hj[0] + hi[0] * hj[2],
            hi[2] * hj[1] + hi[1] * hj[2],
            hi[2] * hj[2],
        )
    };
    let mut vtv = nalgebra::SMatrix::<f64, 5, 5>::zeros();
    for h in homographies {
        let hn = n * h;
        let hn = hn / hn.norm();
        let a = v(&hn, 0, 1);
        let b = v(&hn, 0, 0) - v(&hn, 1, 1);
        vtv += a * a.transpose() + b * b.transpose();
    }
    let eig = vtv.symmetric_eigen();
    let (imin, _) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let mut b = eig.eigenvectors.column(imin).into_owned();
    if b[0] < 0.0 {
        b = -b;
    }
    let (b11, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4]);
    if b11 <= 0.0 || b22 <= 0.0 {
        return None;
    }
    let v0 = -b23 / b22;
    let lambda = b33 - (b13 * b13 + v0 * (-b11 * b23)) / b11;
    if lambda <= 0.0 {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda / b22).sqrt();
    let u0 = -b13 * alpha * alpha / lambda;
    // Undo the conditioning: K = N^-1 Kn.
    let k = Intrinsics { fx: alpha * s, fy: beta * s, cx: u0 * s + c0x, cy: v0 * s + c0y, skew: 0.0 };
    (k.fx.is_finite() && k.fy.is_finite() && k.cx.is_finite() && k.cy.is_finite()).then_some(k)
}

/// The board pose from a plane-to-pixel homography and `K`: `K^-1 H ~ [r1 r2 t]`, scaled to unit `r1`,
/// with the board in front of the camera, and the rotation made orthonormal.
pub fn pose_from_homography(k: &Intrinsics, h: &Matrix3<f64>) -> Option<CameraFromWorld> {
    let km = Matrix3::new(k.fx, k.skew, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0);
    let m = km.try_inverse()? * h;
    let (m1, m2, m3) = (m.column(0).into_owned(), m.column(1).into_owned(), m.column(2).into_owned());
    let mut lambda = 2.0 / (m1.norm() + m2.norm());
    if !lambda.is_finite() {
        return None;
    }
    if m3.z * lambda < 0.0 {
        lambda = -lambda;
    }
    let (r1, r2, t) = (m1 * lambda, m2 * lambda, m3 * lambda);
    let r3 = r1.cross(&r2);
    let r = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let rot = Rotation3::from_matrix_unchecked(u * d * vt);
    Some(CameraFromWorld(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&rot))))
}

/// Residuals and their Jacobian (rows: residuals, columns: parameters); `None` when undefined.
type Linearised = Option<(DVector<f64>, DMatrix<f64>)>;

/// Dense Levenberg-Marquardt (Marquardt's diagonal scaling). `eval` gives residuals and Jacobian,
/// `apply` a parameter step. Returns the solution and its sum of squared residuals.
fn levenberg_marquardt<S: Clone>(
    init: S,
    eval: &dyn Fn(&S) -> Linearised,
    apply: &dyn Fn(&S, &DVector<f64>) -> S,
    max_iterations: usize,
) -> (S, f64) {
    let mut x = init;
    let Some((mut r, mut j)) = eval(&x) else { return (x, f64::INFINITY) };
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    for _ in 0..max_iterations {
        let jtj = j.tr_mul(&j);
        let g = j.tr_mul(&r);
        let mut improved = false;
        while lambda < 1e14 {
            let mut a = jtj.clone();
            for i in 0..a.nrows() {
                let d = jtj[(i, i)].max(1e-12);
                a[(i, i)] += lambda * d;
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -ch.solve(&g);
            let cand = apply(&x, &step);
            match eval(&cand) {
                Some((r2, j2)) if r2.norm_squared() < cost => {
                    let new_cost = r2.norm_squared();
                    let rel = (cost - new_cost) / cost.max(1e-300);
                    x = cand;
                    r = r2;
                    j = j2;
                    cost = new_cost;
                    lambda = (lambda * 0.1).max(1e-12);
                    improved = rel > 1e-14;
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    (x, cost)
}

/// Which intrinsic parameters are free, as Jacobian columns.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Param {
    /// fx = fy together.
    F,
    Fx,
    Fy,
    Cx,
    Cy,
    /// Distortion coefficient by OpenCV index (k1, k2, p1, p2, k3).
    Dist(usize),
}

fn free_params(opts: &ZhangOptions) -> Vec<Param> {
    let mut p = if opts.fix_aspect_ratio { vec![Param::F] } else { vec![Param::Fx, Param::Fy] };
    p.extend([Param::Cx, Param::Cy, Param::Dist(0), Param::Dist(1)]);
    if !opts.fix_tangential {
        p.extend([Param::Dist(2), Param::Dist(3)]);
    }
    if !opts.fix_k3 {
        p.push(Param::Dist(4));
    }
    p
}

#[derive(Debug, Clone)]
struct CamState {
    k: Intrinsics,
    d: Distortion,
    poses: Vec<Isometry3<f64>>,
}

fn dist_add(d: &mut Distortion, i: usize, v: f64) {
    match i {
        0 => d.k1 += v,
        1 => d.k2 += v,
        2 => d.p1 += v,
        3 => d.p2 += v,
        _ => d.k3 += v,
    }
}

/// Left-multiplied pose update `R <- exp(dw) R`, `t <- t + dt`.
fn update_pose(p: &Isometry3<f64>, d: &[f64]) -> Isometry3<f64> {
    let dw = Vector3::new(d[0], d[1], d[2]);
    let dt = Vector3::new(d[3], d[4], d[5]);
    let r = UnitQuaternion::from_rotation_matrix(&so3_exp(&dw)) * p.rotation;
    Isometry3::from_parts(Translation3::from(p.translation.vector + dt), r)
}

/// Residuals (pixel minus observed) and Jacobian of the single-camera problem.
fn eval_camera(
    s: &CamState,
    params: &[Param],
    obj: &[Point3<f64>],
    views: &[&[Point2<f64>]],
) -> Option<(DVector<f64>, DMatrix<f64>)> {
    let ni = params.len();
    let n_rows: usize = views.iter().map(|v| 2 * v.len()).sum();
    let mut r = DVector::zeros(n_rows);
    let mut j = DMatrix::zeros(n_rows, ni + 6 * views.len());
    let mut row = 0;
    for (vi, (pose, pts)) in s.poses.iter().zip(views).enumerate() {
        for (x, m) in obj.iter().zip(pts.iter()) {
            let pj = project_with_jacobian(&s.k, &s.d, pose, x)?;
            r[row] = pj.pixel.x - m.x;
            r[row + 1] = pj.pixel.y - m.y;
            for a in 0..2 {
                for (c, p) in params.iter().enumerate() {
                    j[(row + a, c)] = match p {
                        Param::F => pj.d_intrinsics[(a, 0)] + pj.d_intrinsics[(a, 1)],
                        Param::Fx => pj.d_intrinsics[(a, 0)],
                        Param::Fy => pj.d_intrinsics[(a, 1)],
                        Param::Cx => pj.d_intrinsics[(a, 2)],
                        Param::Cy => pj.d_intrinsics[(a, 3)],
                        Param::Dist(i) => pj.d_distortion[(a, *i)],
                    };
                }
                for c in 0..6 {
                    j[(row + a, ni + 6 * vi + c)] = pj.d_pose[(a, c)];
                }
            }
            row += 2;
        }
    }
    Some((r, j))
}

fn apply_camera(s: &CamState, params: &[Param], d: &DVector<f64>) -> CamState {
    let mut out = s.clone();
    for (c, p) in params.iter().enumerate() {
        match p {
            Param::F => {
                out.k.fx += d[c];
                out.k.fy += d[c];
            }
            Param::Fx => out.k.fx += d[c],
            Param::Fy => out.k.fy += d[c],
            Param::Cx => out.k.cx += d[c],
            Param::Cy => out.k.cy += d[c],
            Param::Dist(i) => dist_add(&mut out.d, *i, d[c]),
        }
    }
    let ni = params.len();
    for (vi, pose) in out.poses.iter_mut().enumerate() {
        let base = ni + 6 * vi;
        *pose = update_pose(pose, &[d[base], d[base + 1], d[base + 2], d[base + 3], d[base + 4], d[base + 5]]);
    }
    out
}

/// Per-view RMS and the overall RMS (OpenCV's definitions) of residuals laid out view after view.
fn rms_from_residuals(r: &DVector<f64>, counts: &[usize]) -> (Vec<f64>, f64) {
    let mut per = Vec::with_capacity(counts.len());
    let (mut total, mut n_total, mut row) = (0.0, 0usize, 0usize);
    for &n in counts {
        let sq: f64 = r.rows(row, 2 * n).norm_squared();
        per.push((sq / n.max(1) as f64).sqrt());
        total += sq;
        n_total += n;
        row += 2 * n;
    }
    (per, (total / n_total.max(1) as f64).sqrt())
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        0.0
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn all_finite(pts: &[Point2<f64>]) -> bool {
    pts.iter().all(|p| p.x.is_finite() && p.y.is_finite())
}

fn lens_finite(l: &Lens) -> bool {
    let (k, d) = (&l.intrinsics, &l.distortion);
    [k.fx, k.fy, k.cx, k.cy, k.skew, d.k1, d.k2, d.p1, d.p2, d.k3].iter().all(|v| v.is_finite())
        && k.fx > 0.0
        && k.fy > 0.0
}

fn plane_xy(obj: &[Point3<f64>]) -> Vec<Vector2<f64>> {
    obj.iter().map(|p| Vector2::new(p.x, p.y)).collect()
}

fn pixels(pts: &[Point2<f64>]) -> Vec<Vector2<f64>> {
    pts.iter().map(|p| p.coords).collect()
}

/// Calibrate one camera from views of a `pattern = (cols, rows)` board with `square_m` squares.
pub fn calibrate_board(
    views: &[BoardView],
    pattern: (usize, usize),
    square_m: f64,
    opts: &ZhangOptions,
) -> Result<BoardCalibration, CalibError> {
    if !(square_m.is_finite() && square_m > 0.0) {
        return Err(CalibError::Invalid(format!("square size {square_m} m must be positive")));
    }
    let n_corners = pattern.0 * pattern.1;
    if pattern.0 < 2 || pattern.1 < 2 {
        return Err(CalibError::Invalid(format!("pattern {}x{} has too few corners", pattern.0, pattern.1)));
    }
    let obj = board_points(pattern, square_m);
    let plane = plane_xy(&obj);
    let mut rejected: Vec<(usize, Rejection)> = Vec::new();
    let mut image_size = None;
    let mut used: Vec<usize> = Vec::new();
    let mut homs: Vec<Matrix3<f64>> = Vec::new();
    for (i, v) in views.iter().enumerate() {
        let obs = match v {
            Err(e) => {
                rejected.push((i, Rejection::NotFound(e.clone())));
                continue;
            }
            Ok(o) => o,
        };
        if obs.corners.len() != n_corners {
            rejected.push((i, Rejection::CornerCount { got: obs.corners.len(), expected: n_corners }));
            continue;
        }
        if !all_finite(&obs.corners) {
            rejected.push((i, Rejection::Degenerate));
            continue;
        }
        let size = *image_size.get_or_insert(obs.image_size);
        if obs.image_size != size {
            rejected.push((i, Rejection::ImageSize { got: obs.image_size, expected: size }));
            continue;
        }
        match homography(&plane, &pixels(&obs.corners)) {
            Some(h) => {
                used.push(i);
                homs.push(h);
            }
            None => rejected.push((i, Rejection::Degenerate)),
        }
    }
    let too_few = |used: usize, rejected: &[(usize, Rejection)]| CalibError::TooFewViews {
        usable: used,
        needed: MIN_VIEWS,
        reasons: rejected.iter().map(|(i, r)| format!("{i}: {r}")).collect::<Vec<_>>().join("; "),
    };
    if used.len() < MIN_VIEWS {
        return Err(too_few(used.len(), &rejected));
    }
    let image_size = image_size.unwrap_or((0, 0));
    let params = free_params(opts);
    loop {
        let k0 = zhang_intrinsics(&homs, image_size)
            .ok_or_else(|| CalibError::Degenerate("Zhang's closed form has no positive-definite solution".into()))?;
        let k0 = if opts.fix_aspect_ratio {
            let f = 0.5 * (k0.fx + k0.fy);
            Intrinsics { fx: f, fy: f, ..k0 }
        } else {
            k0
        };
        let mut poses = Vec::with_capacity(homs.len());
        for h in &homs {
            let p = pose_from_homography(&k0, h)
                .ok_or_else(|| CalibError::Degenerate("a view's pose does not follow from its homography".into()))?;
            poses.push(p.0);
        }
        let obs: Vec<&[Point2<f64>]> =
            used.iter().filter_map(|&i| views[i].as_ref().ok().map(|o| o.corners.as_slice())).collect();
        let init = CamState { k: k0, d: Distortion::default(), poses };
        let eval = |s: &CamState| eval_camera(s, &params, &obj, &obs);
        let apply = |s: &CamState, d: &DVector<f64>| apply_camera(s, &params, d);
        let (sol, cost) = levenberg_marquardt(init, &eval, &apply, opts.max_iterations);
        if !cost.is_finite() {
            return Err(CalibError::Degenerate("the refinement put a board behind the camera".into()));
        }
        let Some((r, _)) = eval(&sol) else {
            return Err(CalibError::Degenerate("the refinement put a board behind the camera".into()));
        };
        let counts = vec![n_corners; obs.len()];
        let (per_view, rms) = rms_from_residuals(&r, &counts);
        let med = median(&per_view);
        // Drop the single worst outlier, re-solve, repeat.
        let worst = per_view.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(k, &v)| (k, v));
        if let Some((k, v)) = worst {
            if v > opts.outlier_factor * med && v > opts.outlier_min_px && used.len() > MIN_VIEWS {
                rejected.push((used[k], Rejection::Outlier { rms_px: v, median_px: med, factor: opts.outlier_factor }));
                used.remove(k);
                homs.remove(k);
                continue;
            }
        }
        rejected.sort_by_key(|r| r.0);
        return Ok(BoardCalibration {
            image_size,
            intrinsics: sol.k,
            distortion: sol.d,
            rms_px: rms,
            per_view_rms_px: per_view,
            view_poses: sol.poses.into_iter().map(CameraFromWorld).collect(),
            views_used: used,
            views_rejected: rejected,
        });
    }
}

/// A camera's lens: intrinsics and distortion (held fixed by [`calibrate_stereo`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Distortion.
    pub distortion: Distortion,
}

impl BoardCalibration {
    /// The calibrated lens.
    pub fn lens(&self) -> Lens {
        Lens { intrinsics: self.intrinsics, distortion: self.distortion }
    }
}

/// The result of [`calibrate_stereo`].
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// `p_right = right_from_left * p_left` (OpenCV's `R`, `T`).
    pub right_from_left: Isometry3<f64>,
    /// RMS over both images' corners (OpenCV's `stereoCalibrate` value: `sqrt(sum sq / (2 x points))`).
    pub rms_px: f64,
    /// `|T|`, metres.
    pub baseline_m: f64,
    /// Pair indices used (both boards found with the full corner count).
    pub pairs_used: Vec<usize>,
    /// `left_camera_from_board` of each used pair.
    pub board_poses: Vec<CameraFromWorld>,
    /// Pairs left out, with the reason.
    pub pairs_rejected: Vec<(usize, Rejection)>,
}

/// Board pose from corners with known intrinsics: homography of the undistorted normalised points, then
/// Levenberg-Marquardt on the pixel residuals.
pub fn board_pose(lens: &Lens, obj: &[Point3<f64>], corners: &[Point2<f64>]) -> Option<CameraFromWorld> {
    let k = &lens.intrinsics;
    let norm: Vec<Vector2<f64>> = corners
        .iter()
        .map(|p| {
            let yd = (p.y - k.cy) / k.fy;
            let xd = (p.x - k.cx - k.skew * yd) / k.fx;
            let (x, y) = lens.distortion.undistort(xd, yd);
            Vector2::new(x, y)
        })
        .collect();
    let h = homography(&plane_xy(obj), &norm)?;
    let unit = Intrinsics { fx: 1.0, fy: 1.0, cx: 0.0, cy: 0.0, skew: 0.0 };
    let p0 = pose_from_homography(&unit, &h)?;
    let eval = |p: &Isometry3<f64>| -> Option<(DVector<f64>, DMatrix<f64>)> {
        let mut r = DVector::zeros(2 * obj.len());
        let mut j = DMatrix::zeros(2 * obj.len(), 6);
        for (i, (x, m)) in obj.iter().zip(corners).enumerate() {
            let pj = project_with_jacobian(&lens.intrinsics, &lens.distortion, p, x)?;
            r[2 * i] = pj.pixel.x - m.x;
            r[2 * i + 1] = pj.pixel.y - m.y;
            for c in 0..6 {
                j[(2 * i, c)] = pj.d_pose[(0, c)];
                j[(2 * i + 1, c)] = pj.d_pose[(1, c)];
            }
        }
        Some((r, j))
    };
    let apply = |p: &Isometry3<f64>, d: &DVector<f64>| update_pose(p, d.as_slice());
    let (p, cost) = levenberg_marquardt(p0.0, &eval, &apply, 50);
    cost.is_finite().then_some(CameraFromWorld(p))
}

fn skew3(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

#[derive(Debug, Clone)]
struct StereoState {
    rel: Isometry3<f64>,
    left: Vec<Isometry3<f64>>,
}

/// Stereo extrinsics with both lenses fixed: Levenberg-Marquardt over the right-from-left pose and each
/// pair's board pose (`left_camera_from_board`), on the corners of both images. Pair `i` is
/// `left_views[i]` with `right_views[i]`; pairs where either board is missing are skipped.
pub fn calibrate_stereo(
    left: &Lens,
    right: &Lens,
    left_views: &[BoardView],
    right_views: &[BoardView],
    pattern: (usize, usize),
    square_m: f64,
) -> Result<StereoCalibration, CalibError> {
    if left_views.len() != right_views.len() {
        return Err(CalibError::Invalid(format!(
            "{} left views but {} right views; give them in pairs",
            left_views.len(),
            right_views.len()
        )));
    }
    if !lens_finite(left) || !lens_finite(right) {
        return Err(CalibError::Invalid(
            "a lens has non-finite or non-positive parameters; calibrate each camera first".into(),
        ));
    }
    if !(square_m.is_finite() && square_m > 0.0) {
        return Err(CalibError::Invalid(format!("square size {square_m} m must be positive")));
    }
    let n_corners = pattern.0 * pattern.1;
    let obj = board_points(pattern, square_m);
    let mut pairs = Vec::new();
    let mut rejected = Vec::new();
    let mut lpts: Vec<&[Point2<f64>]> = Vec::new();
    let mut rpts: Vec<&[Point2<f64>]> = Vec::new();
    let mut lposes = Vec::new();
    let mut rel_inits = Vec::new();
    for (i, (l, r)) in left_views.iter().zip(right_views).enumerate() {
        let (l, r) = match (l, r) {
            (Ok(l), Ok(r)) => (l, r),
            (Err(e), _) | (_, Err(e)) => {
                rejected.push((i, Rejection::NotFound(e.clone())));
                continue;
            }
        };
        if !all_finite(&l.corners) || !all_finite(&r.corners) {
            rejected.push((i, Rejection::Degenerate));
            continue;
        }
        if l.corners.len() != n_corners || r.corners.len() != n_corners {
            rejected
                .push((i, Rejection::CornerCount { got: l.corners.len().min(r.corners.len()), expected: n_corners }));
            continue;
        }
        let (Some(pl), Some(pr)) = (board_pose(left, &obj, &l.corners), board_pose(right, &obj, &r.corners)) else {
            rejected.push((i, Rejection::Degenerate));
            continue;
        };
        pairs.push(i);
        lpts.push(&l.corners);
        rpts.push(&r.corners);
        lposes.push(pl.0);
        rel_inits.push(pr.0 * pl.0.inverse());
    }
    if pairs.is_empty() {
        return Err(CalibError::TooFewViews {
            usable: 0,
            needed: 1,
            reasons: rejected.iter().map(|(i, r)| format!("pair {i}: {r}")).collect::<Vec<_>>().join("; "),
        });
    }
    let eval = |s: &StereoState| -> Option<(DVector<f64>, DMatrix<f64>)> {
        let n = pairs.len();
        let rows = 4 * n * n_corners;
        let mut r = DVector::zeros(rows);
        let mut j = DMatrix::zeros(rows, 6 + 6 * n);
        let rrel = s.rel.rotation.to_rotation_matrix().into_inner();
        let mut row = 0;
        for (v, lp) in s.left.iter().enumerate() {
            let rp = s.rel * lp;
            let rl = lp.rotation.to_rotation_matrix().into_inner();
            for (k, x) in obj.iter().enumerate() {
                let pjl = project_with_jacobian(&left.intrinsics, &left.distortion, lp, x)?;
                r[row] = pjl.pixel.x - lpts[v][k].x;
                r[row + 1] = pjl.pixel.y - lpts[v][k].y;
                for a in 0..2 {
                    for c in 0..6 {
                        j[(row + a, 6 + 6 * v + c)] = pjl.d_pose[(a, c)];
                    }
                }
                row += 2;
                let pjr = project_with_jacobian(&right.intrinsics, &right.distortion, &rp, x)?;
                r[row] = pjr.pixel.x - rpts[v][k].x;
                r[row + 1] = pjr.pixel.y - rpts[v][k].y;
                let dpc = pjr.d_pose.fixed_view::<2, 3>(0, 3).into_owned();
                let p_left = lp * x;
                let ja = dpc * -skew3(&(rrel * p_left.coords));
                let jw = dpc * rrel * -skew3(&(rl * x.coords));
                let jd = dpc * rrel;
                for a in 0..2 {
                    for c in 0..3 {
                        j[(row + a, c)] = ja[(a, c)];
                        j[(row + a, 3 + c)] = dpc[(a, c)];
                        j[(row + a, 6 + 6 * v + c)] = jw[(a, c)];
                        j[(row + a, 6 + 6 * v + 3 + c)] = jd[(a, c)];
                    }
                }
                row += 2;
            }
        }
        Some((r, j))
    };
    let apply = |s: &StereoState, d: &DVector<f64>| StereoState {
        rel: update_pose(&s.rel, &d.as_slice()[0..6]),
        left: s.left.iter().enumerate().map(|(v, p)| update_pose(p, &d.as_slice()[6 + 6 * v..12 + 6 * v])).collect(),
    };
    // Start from the pair whose relative pose explains all pairs best.
    let mut best: Option<(StereoState, f64)> = None;
    for rel in &rel_inits {
        let s = StereoState { rel: *rel, left: lposes.clone() };
        if let Some((r, _)) = eval(&s) {
            let c = r.norm_squared();
            if best.as_ref().is_none_or(|b| c < b.1) {
                best = Some((s, c));
            }
        }
    }
    let Some((init, _)) = best else {
        return Err(CalibError::Degenerate("no pair gives a relative pose with both boards in front".into()));
    };
    let (sol, cost) = levenberg_marquardt(init, &eval, &apply, 200);
    if !cost.is_finite() {
        return Err(CalibError::Degenerate("the stereo refinement diverged".into()));
    }
    let n_pts = 2 * pairs.len() * n_corners;
    Ok(StereoCalibration {
        right_from_left: sol.rel,
        rms_px: (cost / n_pts as f64).sqrt(),
        baseline_m: sol.rel.translation.vector.norm(),
        pairs_used: pairs,
        board_poses: sol.left.into_iter().map(CameraFromWorld).collect(),
        pairs_rejected: rejected,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    const PATTERN: (usize, usize) = (9, 6);
    const SQUARE_M: f64 = 0.025;
    const NUMBERS: [u32; 13] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];

    fn load_side(side: &str, opts: &BoardOptions) -> Option<Vec<BoardView>> {
        let dir = crate::formats::require_reference_data()?;
        let mut out = Vec::new();
        for i in NUMBERS {
            let bytes = std::fs::read(dir.join(format!("calib/opencv_samples_data/{side}{i:02}.jpg"))).ok()?;
            let img = GrayImage::decode(&bytes).ok()?;
            let t = std::time::Instant::now();
            let v = observe_with(&img, PATTERN, opts);
            eprintln!("{side}{i:02}: detection {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
            out.push(v);
        }
        Some(out)
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    /// OpenCV's numbers for the left set (README of the shared data, flags = 0), which came from
    /// `cornerSubPix(winSize = (11, 11))`, a 23x23 window: so [`BoardOptions::opencv_tutorial`]. fx, fy
    /// within 0.5%, cx, cy within 2 px, RMS within 5% (the brief's acceptance bounds; our corners differ
    /// from OpenCV's by < 0.01 px, which moves these numbers far less).
    #[test]
    fn left_set_matches_opencv() {
        let Some(views) = load_side("left", &BoardOptions::opencv_tutorial()) else { return };
        assert!(views.iter().all(Result::is_ok), "the board must be found in all 13 left images");
        let c = calibrate_board(&views, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let k = c.intrinsics;
        eprintln!("left: {k:?} {:?} rms {:.5} per view {:.3?}", c.distortion, c.rms_px, c.per_view_rms_px);
        assert_eq!(c.views_used.len(), 13, "left02 (1.2 px) must be kept: {:?}", c.views_rejected);
        assert!(rel(k.fx, 536.0742) < 0.005 && rel(k.fy, 536.0171) < 0.005, "{k:?}");
        assert!((k.cx - 342.3700).abs() < 2.0 && (k.cy - 235.5376).abs() < 2.0, "{k:?}");
        assert!(rel(c.rms_px, 0.408774) < 0.05, "rms {}", c.rms_px);
        // Per-view pattern: left02 (index 1) is the worst, near OpenCV's 1.220 px (within 10%).
        let worst = c.per_view_rms_px.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        assert_eq!(worst.0, 1);
        assert!(rel(*worst.1, 1.220) < 0.1, "left02 rms {}", worst.1);
        // Every view against OpenCV's per-view values (README) within 0.05 px.
        let cv = [0.193, 1.220, 0.175, 0.194, 0.159, 0.183, 0.238, 0.243, 0.301, 0.168, 0.202, 0.462, 0.175];
        for (ours, theirs) in c.per_view_rms_px.iter().zip(cv) {
            assert!((ours - theirs).abs() < 0.05, "{ours} vs {theirs}");
        }
        // With fx = fy forced: OpenCV's CALIB_FIX_ASPECT_RATIO run gives 536.1087 and RMS 0.408788.
        let opts = ZhangOptions { fix_aspect_ratio: true, ..ZhangOptions::default() };
        let c2 = calibrate_board(&views, PATTERN, SQUARE_M, &opts).unwrap();
        assert!(
            (c2.intrinsics.fx - c2.intrinsics.fy).abs() < 1e-12 && rel(c2.intrinsics.fx, 536.1087) < 0.005,
            "{:?}",
            c2.intrinsics
        );
        assert!(rel(c2.rms_px, 0.408788) < 0.05, "rms {}", c2.rms_px);
    }

    /// Right set against OpenCV (README, flags = 0, 23x23 window), same bounds; then the stereo
    /// baseline over the 13 pairs within 1% of OpenCV's 0.08363 m (`stereoCalibrate`,
    /// CALIB_FIX_INTRINSIC), T per axis within 1 mm, stereo RMS within 5% of 0.44786.
    #[test]
    fn right_set_and_stereo_match_opencv() {
        let opts = BoardOptions::opencv_tutorial();
        let Some(right) = load_side("right", &opts) else { return };
        let Some(left) = load_side("left", &opts) else { return };
        assert!(right.iter().all(Result::is_ok), "the board must be found in all 13 right images");
        let cr = calibrate_board(&right, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let k = cr.intrinsics;
        eprintln!("right: {k:?} {:?} rms {:.5} per view {:.3?}", cr.distortion, cr.rms_px, cr.per_view_rms_px);
        assert!(rel(k.fx, 542.3562) < 0.005 && rel(k.fy, 541.6164) < 0.005, "{k:?}");
        assert!((k.cx - 328.3240).abs() < 2.0 && (k.cy - 246.9469).abs() < 2.0, "{k:?}");
        assert!(rel(cr.rms_px, 0.458718) < 0.05, "rms {}", cr.rms_px);

        let cl = calibrate_board(&left, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let st = calibrate_stereo(&cl.lens(), &cr.lens(), &left, &right, PATTERN, SQUARE_M).unwrap();
        let t = st.right_from_left.translation.vector;
        eprintln!("stereo: T {t:?} baseline {:.6} rms {:.5}", st.baseline_m, st.rms_px);
        assert_eq!(st.pairs_used.len(), 13);
        assert!(rel(st.baseline_m, 0.08363) < 0.01, "baseline {}", st.baseline_m);
        assert!((t - Vector3::new(-0.083612, 0.001046, 0.001325)).amax() < 1e-3, "{t:?}");
        assert!(rel(st.rms_px, 0.447856) < 0.05, "rms {}", st.rms_px);
    }

    /// The default 11x11 window (OpenCV `winSize = (5, 5)`) against OpenCV on OpenCV's own corners with
    /// that window (findChessboardCorners ADAPTIVE_THRESH + NORMALIZE_IMAGE, cornerSubPix (5, 5), 30,
    /// 1e-4; calibrateCamera flags = 0; stereoCalibrate CALIB_FIX_INTRINSIC; opencv-python 4.10.0, run
    /// for this test): left RMS 0.195419, fx 532.8272, fy 532.9460, cx 342.4868, cy 233.8557; right
    /// RMS 0.207020, fx 537.4531, fy 536.9690, cx 327.5857, cy 248.8819; stereo RMS 0.216808, baseline
    /// 0.0832055 m. Half the RMS of the 23x23 window: the smaller window is not biased by neighbouring
    /// edges. Bounds as above (0.5% focal, 2 px principal point, 5% RMS, 1% baseline).
    #[test]
    fn default_window_matches_opencv_with_the_same_window() {
        let opts = BoardOptions::default();
        let Some(left) = load_side("left", &opts) else { return };
        let Some(right) = load_side("right", &opts) else { return };
        let cl = calibrate_board(&left, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let cr = calibrate_board(&right, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        for (c, [rms, fx, fy, cx, cy]) in [
            (&cl, [0.195419, 532.8272, 532.9460, 342.4868, 233.8557]),
            (&cr, [0.207020, 537.4531, 536.9690, 327.5857, 248.8819]),
        ] {
            let k = c.intrinsics;
            eprintln!("{k:?} rms {:.5} per view {:.3?}", c.rms_px, c.per_view_rms_px);
            assert_eq!(c.views_used.len(), 13);
            assert!(rel(k.fx, fx) < 0.005 && rel(k.fy, fy) < 0.005, "{k:?}");
            assert!((k.cx - cx).abs() < 2.0 && (k.cy - cy).abs() < 2.0, "{k:?}");
            assert!(rel(c.rms_px, rms) < 0.05, "rms {}", c.rms_px);
        }
        let st = calibrate_stereo(&cl.lens(), &cr.lens(), &left, &right, PATTERN, SQUARE_M).unwrap();
        eprintln!("stereo: baseline {:.6} rms {:.5}", st.baseline_m, st.rms_px);
        assert!(rel(st.baseline_m, 0.0832055) < 0.01, "baseline {}", st.baseline_m);
        assert!(rel(st.rms_px, 0.216808) < 0.05, "rms {}", st.rms_px);
    }

    fn dist_get(d: &Distortion, i: usize) -> f64 {
        [d.k1, d.k2, d.p1, d.p2, d.k3][i]
    }

    fn truth_camera() -> (Intrinsics, Distortion) {
        (
            Intrinsics { fx: 820.0, fy: 815.0, cx: 652.3, cy: 481.7, skew: 0.0 },
            Distortion { k1: -0.21, k2: 0.08, p1: 0.0012, p2: -0.0007, k3: -0.01 },
        )
    }

    /// Ten seeded board poses 0.25-0.45 m away, tilted up to ~45 degrees, all corners inside 1280x960.
    fn synthetic_views(noise_px: f64, seed: u64) -> (Vec<BoardView>, Vec<Isometry3<f64>>) {
        let (k, d) = truth_camera();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let noise = Normal::new(0.0, noise_px).unwrap();
        let obj = board_points(PATTERN, SQUARE_M);
        let centre = Vector3::new(4.0 * SQUARE_M, 2.5 * SQUARE_M, 0.0);
        let (mut views, mut poses) = (Vec::new(), Vec::new());
        while views.len() < 10 {
            let w = Vector3::new(rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8), rng.gen_range(-0.5..0.5));
            let rot = UnitQuaternion::from_scaled_axis(w);
            let t = Vector3::new(rng.gen_range(-0.1..0.1), rng.gen_range(-0.07..0.07), rng.gen_range(0.25..0.45))
                - rot * centre;
            let pose = Isometry3::from_parts(Translation3::from(t), rot);
            let mut corners = Vec::new();
            for x in &obj {
                let pj = project_with_jacobian(&k, &d, &pose, x).unwrap();
                corners.push(Point2::new(pj.pixel.x + noise.sample(&mut rng), pj.pixel.y + noise.sample(&mut rng)));
            }
            if corners.iter().all(|p| p.x > 0.0 && p.y > 0.0 && p.x < 1279.0 && p.y < 959.0) {
                views.push(Ok(BoardObservation { image_size: (1280, 960), corners }));
                poses.push(pose);
            }
        }
        (views, poses)
    }

    /// Noise-free views: the truth is recovered to round-off (1e-6 px in focal length and principal
    /// point, 1e-8 in the distortion coefficients) and the RMS is ~0.
    #[test]
    fn synthetic_exact_recovery() {
        let (views, poses) = synthetic_views(0.0, 7);
        let c = calibrate_board(&views, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let (k, d) = truth_camera();
        let e = c.intrinsics;
        assert!((e.fx - k.fx).abs() < 1e-6 && (e.fy - k.fy).abs() < 1e-6, "{e:?}");
        assert!((e.cx - k.cx).abs() < 1e-6 && (e.cy - k.cy).abs() < 1e-6, "{e:?}");
        for i in 0..5 {
            assert!((dist_get(&c.distortion, i) - dist_get(&d, i)).abs() < 1e-8, "{:?}", c.distortion);
        }
        assert!(c.rms_px < 1e-8, "{}", c.rms_px);
        for (p, t) in c.view_poses.iter().zip(&poses) {
            assert!((p.0.translation.vector - t.translation.vector).norm() < 1e-9);
        }
    }

    /// 0.1 px Gaussian noise on 540 corners. Over 30 seeds (100..130) of this geometry the errors had
    /// standard deviations of 0.34 px (fx, fy), 0.48 px (cx), 0.40 px (cy) and 0.0018 (k1), so the
    /// bounds are ~4 sigma: 1.5 px focal, 2 px principal point, 0.008 k1. The RMS is the noise level:
    /// 0.1 * sqrt(2) * sqrt(1 - 69/1080) = 0.137 px expected (measured 0.1384, sd 0.0027); 0.012 is
    /// ~4 sigma.
    #[test]
    fn synthetic_noisy_recovery() {
        for seed in [1, 2, 3] {
            let (views, _) = synthetic_views(0.1, seed);
            let c = calibrate_board(&views, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
            let (k, d) = truth_camera();
            let e = c.intrinsics;
            eprintln!("seed {seed}: {e:?} {:?} rms {}", c.distortion, c.rms_px);
            assert!((e.fx - k.fx).abs() < 1.5 && (e.fy - k.fy).abs() < 1.5, "{e:?}");
            assert!((e.cx - k.cx).abs() < 2.0 && (e.cy - k.cy).abs() < 2.0, "{e:?}");
            assert!((c.distortion.k1 - d.k1).abs() < 0.008, "{:?}", c.distortion);
            assert!((c.rms_px - 0.137).abs() < 0.012, "rms {}", c.rms_px);
        }
    }

    /// A mislabelled view (two rows of corners swapped) is dropped as
    /// an outlier and the others still calibrate; a failed detection and a short view are listed with
    /// their reasons.
    #[test]
    fn bad_views_are_rejected_with_reasons() {
        let (mut views, _) = synthetic_views(0.1, 11);
        let Ok(mut bad) = views[3].clone() else { unreachable!() };
        // Rows 0 and 1 swapped: 18 corners one square (~40 px) off.
        let (a, b) = bad.corners.split_at_mut(PATTERN.0);
        a.swap_with_slice(&mut b[..PATTERN.0]);
        views.push(Ok(bad));
        views.push(Err(BoardError::NotVisible { candidates: 0 }));
        views.push(Ok(BoardObservation { image_size: (1280, 960), corners: vec![Point2::origin(); 10] }));
        let c = calibrate_board(&views, PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap();
        let reasons: Vec<String> = c.views_rejected.iter().map(|(i, r)| format!("{i}: {r}")).collect();
        eprintln!("{reasons:?}");
        assert_eq!(c.views_rejected.len(), 3, "{reasons:?}");
        assert!(matches!(c.views_rejected[0], (10, Rejection::Outlier { .. })), "{reasons:?}");
        assert!(matches!(c.views_rejected[1], (11, Rejection::NotFound(_))), "{reasons:?}");
        assert!(matches!(c.views_rejected[2], (12, Rejection::CornerCount { got: 10, expected: 54 })), "{reasons:?}");
        assert_eq!(c.views_used, (0..10).collect::<Vec<_>>());
        // Same bounds as the noisy recovery test.
        assert!((c.intrinsics.fx - 820.0).abs() < 1.5, "{:?}", c.intrinsics);
        let few = calibrate_board(&views[10..], PATTERN, SQUARE_M, &ZhangOptions::default()).unwrap_err();
        assert!(few.to_string().contains("usable board views"), "{few}");
    }

    /// Fixing k3 and the tangential terms holds them at exactly zero.
    #[test]
    fn fixed_parameters_stay_zero() {
        let (views, _) = synthetic_views(0.1, 5);
        let opts = ZhangOptions { fix_k3: true, fix_tangential: true, ..ZhangOptions::default() };
        let c = calibrate_board(&views, PATTERN, SQUARE_M, &opts).unwrap();
        assert_eq!((c.distortion.k3, c.distortion.p1, c.distortion.p2), (0.0, 0.0, 0.0));
        assert!(c.distortion.k1 < -0.1, "{:?}", c.distortion);
    }

    /// Synthetic stereo: a second camera 0.1 m to the right, 0.1 px noise; the baseline comes back
    /// within 1 mm (0.1 px at 0.35 m and f = 820 px is 0.04 mm per corner; 1 mm is a loose bound).
    #[test]
    fn synthetic_stereo() {
        let (k, d) = truth_camera();
        let lens = Lens { intrinsics: k, distortion: d };
        let right_from_left = Isometry3::from_parts(
            Translation3::new(-0.1, 0.002, 0.001),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, -0.05, 0.01)),
        );
        let mut rng = rand_pcg::Pcg64::seed_from_u64(21);
        let noise = Normal::new(0.0, 0.1).unwrap();
        let (left, poses) = synthetic_views(0.1, 21);
        let obj = board_points(PATTERN, SQUARE_M);
        let right: Vec<BoardView> = poses
            .iter()
            .map(|p| {
                let rp = right_from_left * p;
                let corners = obj
                    .iter()
                    .map(|x| {
                        let px = project_with_jacobian(&k, &d, &rp, x).unwrap().pixel;
                        Point2::new(px.x + noise.sample(&mut rng), px.y + noise.sample(&mut rng))
                    })
                    .collect();
                Ok(BoardObservation { image_size: (1280, 960), corners })
            })
            .collect();
        let (mut left, mut right) = (left, right);
        // A pair whose right board was not found, and one with a NaN corner: both skipped, with reasons.
        left.push(left[0].clone());
        right.push(Err(BoardError::NotVisible { candidates: 3 }));
        let Ok(mut nan) = left[1].clone() else { unreachable!() };
        nan.corners[5].x = f64::NAN;
        left.push(Ok(nan));
        right.push(right[1].clone());
        let st = calibrate_stereo(&lens, &lens, &left, &right, PATTERN, SQUARE_M).unwrap();
        assert_eq!(st.pairs_used, (0..10).collect::<Vec<_>>());
        assert!(matches!(st.pairs_rejected[..], [(10, Rejection::NotFound(_)), (11, Rejection::Degenerate)]));
        let truth = right_from_left.translation.vector.norm();
        assert!((st.baseline_m - truth).abs() < 1e-3, "{} vs {truth}", st.baseline_m);
        assert!(st.rms_px < 0.2, "{}", st.rms_px);
    }
}
