//! A camera from known points: normalised DLT, `P = K [R | t]` decomposition, Levenberg-Marquardt
//! refinement.
//!
//! 1. [`parse_points_csv`]: rows `X,Y,Z,u,v` (world metres, pixels in OpenCV's pixel-centre
//!    convention); an optional header line; blank lines and `#` comments skipped.
//! 2. [`dlt_projection`]: Hartley normalisation of the 3D and the 2D points (centroid at the origin,
//!    mean distance sqrt(3) resp. sqrt(2)), the 2n x 12 homogeneous system solved by SVD (right singular
//!    vector of the smallest singular value), denormalised. Needs >= 6 pairs, not all coplanar.
//! 3. [`decompose_projection`]: RQ of the left 3x3 block into `K` (upper triangular, positive
//!    diagonal, `K[2][2] = 1`, skew kept) and a proper rotation `R` (det +1), then `t = K^-1 p4`.
//! 4. [`calibrate`]: Levenberg-Marquardt over the pose, `fx, fy, cx, cy` and the distortion
//!    coefficients chosen in [`DltOptions`] (k1, k2 by default; p1, p2 and k3 on request), with the
//!    analytic Jacobians of [`crate::camera::jacobian::project_with_jacobian`]. Skew is held at zero
//!    (the linear estimate's skew is reported in [`LinearDlt`]).

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix3x4, Point2, Point3, Translation3, UnitQuaternion, Vector2, Vector3,
};

use crate::camera::jacobian::{project_with_jacobian, so3_exp};
use crate::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};

/// Fewest point pairs the DLT accepts (11 degrees of freedom of `P`, two equations per pair).
pub const MIN_POINTS: usize = 6;

/// Thinnest spread of the 3D points relative to the widest (standard deviations along the principal
/// axes) below which they count as coplanar: 1 mm of depth over a 1 m target.
pub const COPLANAR_RATIO: f64 = 1e-3;

/// Errors of the points file and of the calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DltError {
    /// A row of the points CSV is malformed.
    #[error("line {line}: {message}")]
    Csv {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Fewer pairs than the model needs.
    #[error("{needed} point pairs needed, {got} given: {hint}")]
    TooFewPoints {
        /// Pairs given.
        got: usize,
        /// Pairs needed.
        needed: usize,
        /// What to do.
        hint: String,
    },
    /// The points do not determine a camera.
    #[error("degenerate points: {0}")]
    Degenerate(String),
    /// The refinement could not proceed.
    #[error("refinement failed: {0}")]
    Refinement(String),
}

/// A known world point and where it was seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPair {
    /// World coordinates, metres.
    pub world: Point3<f64>,
    /// Image coordinates, pixels (pixel centres at integers).
    pub pixel: Point2<f64>,
}

const COLUMNS: [&str; 5] = ["X", "Y", "Z", "u", "v"];

/// Parse a points CSV: five comma-separated columns `X,Y,Z,u,v` per line, an optional header line
/// (a first line whose fields are not numbers), blank lines and lines starting with `#` skipped.
pub fn parse_points_csv(text: &str) -> Result<Vec<PointPair>, DltError> {
    let mut pairs = Vec::new();
    let mut seen_content = false;
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let body = raw.trim();
        if body.is_empty() || body.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = body.split(',').map(str::trim).collect();
        let first_content = !seen_content;
        seen_content = true;
        if first_content && fields.iter().all(|f| f.parse::<f64>().is_err()) {
            if fields.len() != COLUMNS.len() {
                return Err(DltError::Csv {
                    line,
                    message: format!("header has {} columns, expected 5: X,Y,Z,u,v", fields.len()),
                });
            }
            continue;
        }
        if fields.len() != COLUMNS.len() {
            return Err(DltError::Csv {
                line,
                message: format!(
                    "{} columns, expected 5: X,Y,Z,u,v (metres, metres, metres, pixels, pixels)",
                    fields.len()
                ),
            });
        }
        let mut v = [0.0; 5];
        for (k, field) in fields.iter().enumerate() {
            let x: f64 = field.parse().map_err(|_| DltError::Csv {
                line,
                message: format!("column {}: `{}` is not a number", COLUMNS[k], clip(field)),
            })?;
            if !x.is_finite() {
                return Err(DltError::Csv {
                    line,
                    message: format!("column {}: `{}` is not a finite number", COLUMNS[k], clip(field)),
                });
            }
            v[k] = x;
        }
        pairs.push(PointPair { world: Point3::new(v[0], v[1], v[2]), pixel: Point2::new(v[3], v[4]) });
    }
    Ok(pairs)
}

fn clip(s: &str) -> String {
    let mut out: String = s.chars().take(40).collect();
    if s.chars().nth(40).is_some() {
        out.push_str("...");
    }
    out
}

/// Which parameters the refinement estimates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DltOptions {
    /// Estimate k1 and k2 (default true). When false the distortion stays zero.
    pub radial: bool,
    /// Also estimate the tangential p1, p2 (default false).
    pub tangential: bool,
    /// Also estimate k3 (default false; needs `radial`).
    pub k3: bool,
    /// Iteration limit of Levenberg-Marquardt (default 200).
    pub max_iterations: usize,
}

impl Default for DltOptions {
    fn default() -> Self {
        DltOptions { radial: true, tangential: false, k3: false, max_iterations: 200 }
    }
}

impl DltOptions {
    /// The model `n` point pairs support with a margin: k1, k2 always; p1, p2 and k3 once the pairs
    /// give at least four equations per parameter (`2 n >= 4 * 14` resp. `4 * 15`, i.e. 28 and 30
    /// pairs). Fewer equations per parameter fit the noise of hand-measured points.
    pub fn for_point_count(n: usize) -> Self {
        DltOptions { tangential: 2 * n >= 4 * 14, k3: 2 * n >= 4 * 15, ..DltOptions::default() }
    }

    /// Indices into OpenCV's `k1, k2, p1, p2, k3` of the estimated coefficients.
    fn distortion_indices(&self) -> Vec<usize> {
        let mut idx = Vec::new();
        if self.radial {
            idx.extend([0, 1]);
        }
        if self.tangential {
            idx.extend([2, 3]);
        }
        if self.k3 {
            idx.push(4);
        }
        idx
    }
}

/// The linear estimate, before refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearDlt {
    /// The projection matrix, scaled so that the last row's first three entries have unit norm and
    /// the left 3x3 block has a positive determinant.
    pub projection: Matrix3x4<f64>,
    /// `K` from the decomposition, skew included.
    pub intrinsics: Intrinsics,
    /// `[R | t]` from the decomposition.
    pub camera_from_world: CameraFromWorld,
    /// RMS reprojection error of the linear camera (no distortion), pixels per point.
    pub rms_px: f64,
}

/// One-sigma uncertainties of the refined parameters, from the Gauss-Newton covariance
/// `s^2 (J^T J)^-1` with `s^2` the residual variance per coordinate (`sum r^2 / (2n - parameters)`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ParameterStd {
    /// fx, fy, cx, cy, pixels.
    pub intrinsics: [f64; 4],
    /// k1, k2, p1, p2, k3 (zero where not estimated).
    pub distortion: [f64; 5],
    /// Rotation (left perturbation), radians, per axis.
    pub rotation_rad: [f64; 3],
    /// Translation, metres, per axis.
    pub translation_m: [f64; 3],
}

/// The calibrated camera and how well it fits.
#[derive(Debug, Clone, PartialEq)]
pub struct DltResult {
    /// The refined camera.
    pub camera: CameraModel,
    /// RMS reprojection error, pixels per point (`sqrt(sum |r|^2 / n)`, as OpenCV reports it).
    pub rms_px: f64,
    /// Per point: projected minus observed pixel, in input order.
    pub residuals: Vec<Vector2<f64>>,
    /// The linear estimate the refinement started from.
    pub linear: LinearDlt,
    /// Parameter uncertainties.
    pub std: ParameterStd,
    /// Levenberg-Marquardt iterations used.
    pub iterations: usize,
}

/// Similarity normalising 3D points: centroid to the origin, mean distance sqrt(3).
fn normalise_3d(points: &[Point3<f64>]) -> (nalgebra::Matrix4<f64>, f64) {
    let n = points.len() as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mean = points.iter().map(|p| (p.coords - c).norm()).sum::<f64>() / n;
    let s = if mean > 0.0 { 3f64.sqrt() / mean } else { 1.0 };
    let mut t = nalgebra::Matrix4::identity() * s;
    t[(3, 3)] = 1.0;
    t[(0, 3)] = -s * c.x;
    t[(1, 3)] = -s * c.y;
    t[(2, 3)] = -s * c.z;
    (t, mean)
}

/// Similarity normalising 2D points: centroid to the origin, mean distance sqrt(2).
fn normalise_2d(points: &[Point2<f64>]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let c = points.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
    let mean = points.iter().map(|p| (p.coords - c).norm()).sum::<f64>() / n;
    let s = if mean > 0.0 { 2f64.sqrt() / mean } else { 1.0 };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// Check that the 3D points span a volume: error when they are (close to) coplanar or collinear.
fn check_spread(pairs: &[PointPair]) -> Result<(), DltError> {
    let n = pairs.len() as f64;
    let c = pairs.iter().fold(Vector3::zeros(), |a, p| a + p.world.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in pairs {
        let d = p.world.coords - c;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = cov.symmetric_eigen();
    let mut sd: Vec<f64> = eig.eigenvalues.iter().map(|&e| e.max(0.0).sqrt()).collect();
    sd.sort_by(f64::total_cmp);
    if sd[2] <= 0.0 || !sd[2].is_finite() {
        return Err(DltError::Degenerate("all 3D points are the same point: measure distinct points".into()));
    }
    if sd[1] < COPLANAR_RATIO * sd[2] {
        return Err(DltError::Degenerate(format!(
            "the 3D points lie on a line (spread {:.3e} m across, {:.3e} m along): the DLT needs points \
             spread over a volume",
            sd[1], sd[2]
        )));
    }
    if sd[0] < COPLANAR_RATIO * sd[2] {
        return Err(DltError::Degenerate(format!(
            "the 3D points are coplanar (spread {:.3e} m off their plane, {:.3e} m within it): the DLT \
             needs points off a single plane; add points at other depths, or calibrate a planar target \
             with the checkerboard method (calib::zhang)",
            sd[0], sd[2]
        )));
    }
    Ok(())
}

/// The projection matrix from >= 6 non-coplanar pairs by normalised DLT. Scaled so that the first three
/// entries of its last row have unit norm and the left 3x3 block has a positive determinant.
pub fn dlt_projection(pairs: &[PointPair]) -> Result<Matrix3x4<f64>, DltError> {
    if pairs.len() < MIN_POINTS {
        return Err(DltError::TooFewPoints {
            got: pairs.len(),
            needed: MIN_POINTS,
            hint: "the DLT solves 11 unknowns from two equations per pair: measure more known points".into(),
        });
    }
    if pairs
        .iter()
        .any(|p| !(p.world.coords.iter().all(|v| v.is_finite()) && p.pixel.coords.iter().all(|v| v.is_finite())))
    {
        return Err(DltError::Degenerate("a coordinate is not finite".into()));
    }
    check_spread(pairs)?;
    let worlds: Vec<Point3<f64>> = pairs.iter().map(|p| p.world).collect();
    let pixels: Vec<Point2<f64>> = pairs.iter().map(|p| p.pixel).collect();
    let (t3, _) = normalise_3d(&worlds);
    let t2 = normalise_2d(&pixels);
    let n = pairs.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 12);
    for (i, p) in pairs.iter().enumerate() {
        let x = t3 * p.world.to_homogeneous();
        let uv = t2 * p.pixel.to_homogeneous();
        let (u, v) = (uv.x / uv.z, uv.y / uv.z);
        for k in 0..4 {
            a[(2 * i, k)] = x[k];
            a[(2 * i, 8 + k)] = -u * x[k];
            a[(2 * i + 1, 4 + k)] = x[k];
            a[(2 * i + 1, 8 + k)] = -v * x[k];
        }
    }
    let svd = a.svd(false, true);
    let Some(v_t) = svd.v_t else {
        return Err(DltError::Degenerate("the SVD of the DLT system failed".into()));
    };
    let s = &svd.singular_values;
    let mut order: Vec<usize> = (0..s.len()).collect();
    order.sort_by(|&i, &j| s[i].total_cmp(&s[j]));
    let (smallest, second) = (order[0], order[1]);
    let largest = order[order.len() - 1];
    if s[second] <= 1e-12 * s[largest] {
        return Err(DltError::Degenerate(
            "the DLT system has more than one solution (the points and the camera centre lie on a \
             critical surface): add points in other places"
                .into(),
        ));
    }
    let row = v_t.row(smallest);
    let pn = Matrix3x4::from_fn(|r, c| row[4 * r + c]);
    // Denormalise: x = T2^-1 Pn T3 X.
    let Some(t2_inv) = t2.try_inverse() else {
        return Err(DltError::Degenerate("all pixels are the same: the points were not seen apart".into()));
    };
    let mut p = t2_inv * pn * t3;
    let m3 = Vector3::new(p[(2, 0)], p[(2, 1)], p[(2, 2)]).norm();
    if !(m3 > 0.0 && m3.is_finite()) {
        return Err(DltError::Degenerate("the projection has no finite camera (points at infinity?)".into()));
    }
    p /= m3;
    if p.fixed_view::<3, 3>(0, 0).determinant() < 0.0 {
        p = -p;
    }
    Ok(p)
}

/// Decompose `P = lambda K [R | t]` by RQ: `K` upper triangular with positive diagonal and `K[2][2] = 1`
/// (skew as found), `R` a proper rotation, `t = K^-1 p4 / lambda`. Fails if the left block is singular.
pub fn decompose_projection(p: &Matrix3x4<f64>) -> Result<(Intrinsics, CameraFromWorld), DltError> {
    let mut p = *p;
    let mut m: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
    let det = m.determinant();
    if !(det.abs() > 0.0 && det.is_finite()) {
        return Err(DltError::Degenerate("the projection's left 3x3 block is singular".into()));
    }
    if det < 0.0 {
        p = -p;
        m = -m;
    }
    // RQ through QR of the row-flipped transpose: with J the exchange matrix, (J M)^T = Q U gives
    // M = (J U^T J) (J Q^T), upper triangular times orthogonal.
    let j = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
    let qr = (j * m).transpose().qr();
    let (q, u) = (qr.q(), qr.r());
    let mut k = j * u.transpose() * j;
    let mut r = j * q.transpose();
    // Make K's diagonal positive: K D, D R with D = diag(sign K_ii).
    for i in 0..3 {
        if k[(i, i)] < 0.0 {
            for row in 0..3 {
                k[(row, i)] = -k[(row, i)];
            }
            for col in 0..3 {
                r[(i, col)] = -r[(i, col)];
            }
        }
    }
    if r.determinant() < 0.0 {
        return Err(DltError::Degenerate("the decomposition gave an improper rotation".into()));
    }
    let p4 = Vector3::new(p[(0, 3)], p[(1, 3)], p[(2, 3)]);
    let Some(k_inv) = k.try_inverse() else {
        return Err(DltError::Degenerate("K is singular".into()));
    };
    let t = k_inv * p4;
    let scale = k[(2, 2)];
    let kn = k / scale;
    let intrinsics = Intrinsics { fx: kn[(0, 0)], fy: kn[(1, 1)], cx: kn[(0, 2)], cy: kn[(1, 2)], skew: kn[(0, 1)] };
    let rot = nalgebra::Rotation3::from_matrix_unchecked(r);
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    let q = UnitQuaternion::from_quaternion(q.into_inner());
    Ok((intrinsics, CameraFromWorld(Isometry3::from_parts(Translation3::from(t), q))))
}

struct State {
    intrinsics: Intrinsics,
    distortion: Distortion,
    pose: Isometry3<f64>,
}

impl State {
    fn residuals(&self, pairs: &[PointPair]) -> Option<Vec<Vector2<f64>>> {
        pairs
            .iter()
            .map(|p| {
                let pc = self.pose * p.world;
                let (x, y) = CameraModel::normalise(&pc)?;
                let (xd, yd) = self.distortion.distort(x, y);
                let k = &self.intrinsics;
                let px = Vector2::new(k.fx * xd + k.skew * yd + k.cx, k.fy * yd + k.cy);
                Some(px - p.pixel.coords)
            })
            .collect()
    }

    fn coefficients(&self) -> [f64; 5] {
        let d = &self.distortion;
        [d.k1, d.k2, d.p1, d.p2, d.k3]
    }

    /// Apply an update vector `[dw, dt, dfx, dfy, dcx, dcy, d(distortion at idx)...]`.
    fn updated(&self, delta: &DVector<f64>, idx: &[usize]) -> State {
        let dw = Vector3::new(delta[0], delta[1], delta[2]);
        let dt = Vector3::new(delta[3], delta[4], delta[5]);
        let rot = UnitQuaternion::from_rotation_matrix(&so3_exp(&dw)) * self.pose.rotation;
        let rot = UnitQuaternion::from_quaternion(rot.into_inner());
        let t = self.pose.translation.vector + dt;
        let mut k = self.intrinsics;
        k.fx += delta[6];
        k.fy += delta[7];
        k.cx += delta[8];
        k.cy += delta[9];
        let mut c = self.coefficients();
        for (n, &i) in idx.iter().enumerate() {
            c[i] += delta[10 + n];
        }
        State {
            intrinsics: k,
            distortion: Distortion { k1: c[0], k2: c[1], p1: c[2], p2: c[3], k3: c[4] },
            pose: Isometry3::from_parts(Translation3::from(t), rot),
        }
    }

    /// `J^T J`, `J^T r` and the cost `sum |r|^2`; `None` if a point is behind the camera.
    fn normal_equations(&self, pairs: &[PointPair], idx: &[usize]) -> Option<(DMatrix<f64>, DVector<f64>, f64)> {
        let np = 10 + idx.len();
        let mut jtj = DMatrix::zeros(np, np);
        let mut jtr = DVector::zeros(np);
        let mut cost = 0.0;
        let mut row = DMatrix::zeros(2, np);
        for p in pairs {
            let pj = project_with_jacobian(&self.intrinsics, &self.distortion, &self.pose, &p.world)?;
            let r = pj.pixel.coords - p.pixel.coords;
            cost += r.norm_squared();
            for a in 0..2 {
                for c in 0..6 {
                    row[(a, c)] = pj.d_pose[(a, c)];
                }
                for c in 0..4 {
                    row[(a, 6 + c)] = pj.d_intrinsics[(a, c)];
                }
                for (n, &i) in idx.iter().enumerate() {
                    row[(a, 10 + n)] = pj.d_distortion[(a, i)];
                }
            }
            jtj += row.transpose() * &row;
            jtr += row.transpose() * r;
        }
        Some((jtj, jtr, cost))
    }
}

fn rms(residuals: &[Vector2<f64>]) -> f64 {
    if residuals.is_empty() {
        return 0.0;
    }
    (residuals.iter().map(Vector2::norm_squared).sum::<f64>() / residuals.len() as f64).sqrt()
}

/// Calibrate a camera from known points: DLT, decomposition, then Levenberg-Marquardt over the pose,
/// `fx, fy, cx, cy` and the distortion coefficients `options` selects (skew held at 0). The refinement
/// needs at least as many equations (2 per pair) as parameters (10 + the distortion coefficients).
pub fn calibrate(
    pairs: &[PointPair],
    name: &str,
    width: u32,
    height: u32,
    options: &DltOptions,
) -> Result<DltResult, DltError> {
    if options.k3 && !options.radial {
        return Err(DltError::Refinement("k3 without k1, k2: set `radial` too".into()));
    }
    let projection = dlt_projection(pairs)?;
    let (lin_k, lin_pose) = decompose_projection(&projection)?;
    let lin_state = State { intrinsics: lin_k, distortion: Distortion::default(), pose: lin_pose.0 };
    let Some(lin_res) = lin_state.residuals(pairs) else {
        return Err(DltError::Degenerate(
            "some points lie behind the linear camera: check that X, Y, Z are right-handed and that u, v \
             are not swapped"
                .into(),
        ));
    };
    let linear = LinearDlt { projection, intrinsics: lin_k, camera_from_world: lin_pose, rms_px: rms(&lin_res) };

    let idx = options.distortion_indices();
    let np = 10 + idx.len();
    if 2 * pairs.len() < np {
        return Err(DltError::TooFewPoints {
            got: pairs.len(),
            needed: np.div_ceil(2),
            hint: format!(
                "refining {np} parameters needs at least {np} equations (2 per pair): measure more points or \
                 estimate fewer distortion coefficients"
            ),
        });
    }
    let mut state =
        State { intrinsics: Intrinsics { skew: 0.0, ..lin_k }, distortion: Distortion::default(), pose: lin_pose.0 };
    let Some((mut jtj, mut jtr, mut cost)) = state.normal_equations(pairs, &idx) else {
        return Err(DltError::Refinement("a point is behind the initial camera".into()));
    };
    let mut lambda = 1e-3;
    let mut iterations = 0;
    while iterations < options.max_iterations {
        iterations += 1;
        let mut accepted = false;
        while lambda < 1e16 {
            let mut a = jtj.clone();
            for i in 0..np {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = -chol.solve(&jtr);
            let candidate = state.updated(&delta, &idx);
            match candidate.normal_equations(pairs, &idx) {
                Some((j2, r2, c2)) if c2 <= cost => {
                    let small_step = delta.norm() <= 1e-15 * (1.0 + state_norm(&state));
                    let small_gain = cost - c2 <= 1e-15 * cost;
                    state = candidate;
                    jtj = j2;
                    jtr = r2;
                    cost = c2;
                    lambda = (lambda / 10.0).max(1e-12);
                    accepted = !(small_step || small_gain);
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted {
            break;
        }
    }

    let Some(residuals) = state.residuals(pairs) else {
        return Err(DltError::Refinement("a point ended behind the refined camera".into()));
    };
    let dof = (2 * pairs.len()).saturating_sub(np);
    let sigma2 = if dof > 0 { cost / dof as f64 } else { 0.0 };
    let mut std = ParameterStd::default();
    if let Some(cov) = jtj.clone().try_inverse() {
        let sd = |i: usize| (cov[(i, i)].max(0.0) * sigma2).sqrt();
        std.rotation_rad = [sd(0), sd(1), sd(2)];
        std.translation_m = [sd(3), sd(4), sd(5)];
        std.intrinsics = [sd(6), sd(7), sd(8), sd(9)];
        for (n, &i) in idx.iter().enumerate() {
            std.distortion[i] = sd(10 + n);
        }
    }
    let camera = CameraModel {
        name: name.to_string(),
        width,
        height,
        intrinsics: state.intrinsics,
        distortion: state.distortion,
        camera_from_world: CameraFromWorld(state.pose),
    };
    Ok(DltResult { camera, rms_px: rms(&residuals), residuals, linear, std, iterations })
}

fn state_norm(s: &State) -> f64 {
    let k = &s.intrinsics;
    (k.fx.abs() + k.fy.abs() + k.cx.abs() + k.cy.abs()) + s.pose.translation.vector.norm()
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // exact values (skew held at 0, parsed numbers) are compared exactly
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64;

    fn truth(distortion: Distortion) -> CameraModel {
        CameraModel {
            name: "truth".into(),
            width: 1280,
            height: 1024,
            intrinsics: Intrinsics { fx: 1150.0, fy: 1140.0, cx: 652.3, cy: 505.8, skew: 0.0 },
            distortion,
            camera_from_world: CameraFromWorld::look_at(
                &Point3::new(3.2, -2.1, 2.4),
                &Point3::new(0.1, 0.2, 1.0),
                &Vector3::z(),
            ),
        }
    }

    /// `n` points uniformly in a 2 m x 2 m x 1.8 m volume that project onto the sensor.
    fn points(cam: &CameraModel, n: usize, noise_px: f64, seed: u64) -> Vec<PointPair> {
        let mut rng = Pcg64::seed_from_u64(seed);
        let normal = Normal::new(0.0, 1.0).unwrap();
        let mut out = Vec::new();
        while out.len() < n {
            let w = Point3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(0.1..1.9));
            let Some(px) = cam.project(&w) else { continue };
            if !cam.in_image(&px) {
                continue;
            }
            let noise = Vector2::new(normal.sample(&mut rng), normal.sample(&mut rng)) * noise_px;
            out.push(PointPair { world: w, pixel: px + noise });
        }
        out
    }

    fn rotation_error(a: &CameraModel, b: &CameraModel) -> f64 {
        a.camera_from_world.0.rotation.angle_to(&b.camera_from_world.0.rotation)
    }

    /// Exact data, no distortion: the linear DLT alone recovers K, R, t to round-off.
    #[test]
    fn linear_dlt_is_exact_on_exact_data() {
        let cam = truth(Distortion::default());
        let pairs = points(&cam, 20, 0.0, 1);
        let p = dlt_projection(&pairs).unwrap();
        let (k, pose) = decompose_projection(&p).unwrap();
        // Round-off of an SVD of a well-conditioned (normalised) 40x12 system, amplified by the
        // denormalisation (~1e3 pixels): 1e-8 px leaves a margin of ~1e3 over what is seen (~1e-11).
        assert!((k.fx - 1150.0).abs() < 1e-8 && (k.fy - 1140.0).abs() < 1e-8, "{k:?}");
        assert!((k.cx - 652.3).abs() < 1e-8 && (k.cy - 505.8).abs() < 1e-8 && k.skew.abs() < 1e-8, "{k:?}");
        assert!(pose.0.rotation.angle_to(&cam.camera_from_world.0.rotation) < 1e-11);
        assert!((pose.0.translation.vector - cam.camera_from_world.0.translation.vector).norm() < 1e-11);
        let r = pose.0.rotation.to_rotation_matrix().into_inner();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    /// Exact data with distortion k1, k2, p1, p2, k3: the full refinement recovers every parameter to
    /// ~1e-9 (relative), the residuals vanish.
    #[test]
    fn refinement_is_exact_on_exact_data() {
        let d = Distortion { k1: -0.21, k2: 0.09, p1: 8e-4, p2: -5e-4, k3: -0.02 };
        let cam = truth(d);
        let pairs = points(&cam, 60, 0.0, 2);
        let opts = DltOptions { tangential: true, k3: true, ..DltOptions::default() };
        let res = calibrate(&pairs, "c", 1280, 1024, &opts).unwrap();
        let k = res.camera.intrinsics;
        // Converged Levenberg-Marquardt on exact data stops at round-off of the residuals (~1e-12 px);
        // parameters follow to ~1e-10 relative; 1e-9 is the brief's target.
        assert!(res.rms_px < 1e-9, "rms {}", res.rms_px);
        assert!((k.fx - 1150.0).abs() < 1e-9 * 1150.0 && (k.fy - 1140.0).abs() < 1e-9 * 1140.0, "{k:?}");
        assert!((k.cx - 652.3).abs() < 1e-9 * 652.3 && (k.cy - 505.8).abs() < 1e-9 * 505.8, "{k:?}");
        let got = res.camera.distortion;
        for (a, b) in [(got.k1, d.k1), (got.k2, d.k2), (got.p1, d.p1), (got.p2, d.p2), (got.k3, d.k3)] {
            assert!((a - b).abs() < 1e-9, "{got:?} vs {d:?}");
        }
        assert!(rotation_error(&res.camera, &cam) < 1e-9);
        let dt = res.camera.camera_from_world.0.translation.vector - cam.camera_from_world.0.translation.vector;
        assert!(dt.norm() < 1e-9);
        // The linear start was biased by the distortion (points up to ~0.45 normalised from the axis).
        assert!(res.linear.rms_px > 1.0, "linear rms {}", res.linear.rms_px);
    }

    /// 60 points, k1 and k2 distortion, 0.2 px Gaussian noise per coordinate: the default model.
    #[test]
    fn noisy_points_recover_the_camera() {
        let d = Distortion { k1: -0.18, k2: 0.07, ..Distortion::default() };
        let cam = truth(d);
        let pairs = points(&cam, 60, 0.2, 3);
        let res = calibrate(&pairs, "c", 1280, 1024, &DltOptions::default()).unwrap();
        let k = res.camera.intrinsics;
        let s = res.std;
        eprintln!(
            "noisy DLT: rms {:.3} px (linear {:.3}), fx {:+.3} fy {:+.3} cx {:+.3} cy {:+.3} px, k1 {:+.4} k2 {:+.4}, \
             R {:.2e} rad, t {:.2e} m; sd {:?}",
            res.rms_px,
            res.linear.rms_px,
            k.fx - 1150.0,
            k.fy - 1140.0,
            k.cx - 652.3,
            k.cy - 505.8,
            res.camera.distortion.k1 - d.k1,
            res.camera.distortion.k2 - d.k2,
            rotation_error(&res.camera, &cam),
            (res.camera.camera_from_world.0.translation.vector - cam.camera_from_world.0.translation.vector).norm(),
            s
        );
        // The fit's residual is the noise minus what the 12 parameters absorb:
        // 0.2 * sqrt(2) * sqrt((120 - 12) / 120) = 0.27 px per point expected; 0.2..0.35 allows for
        // the spread of a 120-sample estimate (about 7 %).
        assert!(res.rms_px > 0.2 && res.rms_px < 0.35, "rms {}", res.rms_px);
        // Each parameter within 4 of its own standard deviations (Gauss-Newton covariance with the
        // fitted noise level; 4 sigma fails by chance with probability 6e-5 per parameter) ...
        let within = |got: f64, want: f64, sd: f64, what: &str| {
            assert!((got - want).abs() < 4.0 * sd, "{what}: {got} vs {want} (sd {sd})");
        };
        within(k.fx, 1150.0, s.intrinsics[0], "fx");
        within(k.fy, 1140.0, s.intrinsics[1], "fy");
        within(k.cx, 652.3, s.intrinsics[2], "cx");
        within(k.cy, 505.8, s.intrinsics[3], "cy");
        within(res.camera.distortion.k1, d.k1, s.distortion[0], "k1");
        within(res.camera.distortion.k2, d.k2, s.distortion[1], "k2");
        let t_got = res.camera.camera_from_world.0.translation.vector;
        let t_want = cam.camera_from_world.0.translation.vector;
        for i in 0..3 {
            within(t_got[i], t_want[i], s.translation_m[i], "t");
        }
        let rot_sd = s.rotation_rad.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(rotation_error(&res.camera, &cam) < 4.0 * rot_sd, "rotation");
        // ... and those deviations are small in absolute terms, so the test means something: focal
        // length and principal point to a few pixels, k1 to 0.02, k2 to 0.1 (k2 acts at the image
        // corners only), pose to a centimetre and 0.2 degrees. Measured for this seed: sd fx 1.1 px,
        // cx 1.8 px, k1 0.010, k2 0.050, t 7 mm, R 1.5e-3 rad (cx and the rotation trade off).
        assert!(s.intrinsics.iter().all(|&v| v < 3.0), "{s:?}");
        assert!(s.distortion[0] < 0.02 && s.distortion[1] < 0.1, "{s:?}");
        assert!(s.translation_m.iter().all(|&v| v < 0.01) && rot_sd < 3e-3, "{s:?}");
        // The refinement removes the distortion bias of the linear camera.
        assert!(res.linear.rms_px > 2.0 * res.rms_px, "linear {} refined {}", res.linear.rms_px, res.rms_px);
        assert_eq!(res.residuals.len(), 60);
        assert_eq!(res.camera.intrinsics.skew, 0.0);
    }

    #[test]
    fn coplanar_points_are_rejected() {
        let cam = truth(Distortion::default());
        let mut pairs = points(&cam, 30, 0.0, 4);
        for p in &mut pairs {
            p.world.z = 0.5;
            p.pixel = cam.project(&p.world).unwrap();
        }
        let e = calibrate(&pairs, "c", 1280, 1024, &DltOptions::default()).unwrap_err().to_string();
        assert!(e.contains("coplanar") && e.contains("calib::zhang"), "{e}");
        let e = dlt_projection(&pairs[..5]).unwrap_err().to_string();
        assert!(e.contains("6 point pairs needed, 5 given"), "{e}");
        // Collinear.
        for (i, p) in pairs.iter_mut().enumerate() {
            p.world = Point3::new(i as f64 * 0.1, 0.0, 1.0);
        }
        let e = dlt_projection(&pairs).unwrap_err().to_string();
        assert!(e.contains("on a line"), "{e}");
    }

    #[test]
    fn too_few_points_for_the_model() {
        assert_eq!(DltOptions::for_point_count(27), DltOptions::default());
        assert!(DltOptions::for_point_count(28).tangential && !DltOptions::for_point_count(29).k3);
        assert!(DltOptions::for_point_count(30).k3);
        let cam = truth(Distortion::default());
        let pairs = points(&cam, 6, 0.0, 5);
        let opts = DltOptions { tangential: true, k3: true, ..DltOptions::default() };
        let e = calibrate(&pairs, "c", 1280, 1024, &opts).unwrap_err().to_string();
        assert!(e.contains("8 point pairs needed, 6 given"), "{e}");
        // 6 points suffice for the default 12 parameters; exact data fits exactly.
        let res = calibrate(&pairs, "c", 1280, 1024, &DltOptions::default()).unwrap();
        assert!(res.rms_px < 1e-6, "{}", res.rms_px);
    }

    #[test]
    fn csv_parsing() {
        let text = "# known points\nX,Y,Z,u,v\n\n0, 0, 0, 100.5, 200\n1,0,0,300,200.25\r\n# done\n";
        let pairs = parse_points_csv(text).unwrap();
        assert_eq!(pairs.len(), 2);
        assert_eq!(pairs[0].pixel, Point2::new(100.5, 200.0));
        assert_eq!(pairs[1].world, Point3::new(1.0, 0.0, 0.0));
        let no_header = parse_points_csv("1,2,3,4,5\n").unwrap();
        assert_eq!(no_header.len(), 1);
        let bad = "X,Y,Z,u,v\n1,2,3,4,5\n\n# c\n1,2,3,4,5\n1,2,3,4,5\n1,2,3,abc,5\n";
        let e = parse_points_csv(bad).unwrap_err().to_string();
        assert_eq!(e, "line 7: column u: `abc` is not a number");
        let e = parse_points_csv("1,2,3,4\n").unwrap_err().to_string();
        assert!(e.starts_with("line 1: 4 columns, expected 5"), "{e}");
        let e = parse_points_csv("1,2,3,4,5\nX,Y,Z,u,v\n").unwrap_err().to_string();
        assert_eq!(e, "line 2: column X: `X` is not a number");
        let e = parse_points_csv("1,2,inf,4,5\n").unwrap_err().to_string();
        assert!(e.contains("column Z: `inf` is not a finite number"), "{e}");
    }
}
