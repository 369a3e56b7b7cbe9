//! Checkerboard inner-corner detection with sub-pixel refinement (our own detector, no OpenCV).
//!
//! Pipeline:
//! 1. Gaussian blur (sigma 1.5 px) and a saddle response `max(0, Lxy^2 - Lxx Lyy)` (the negative Hessian
//!    determinant: an X-junction of a checkerboard is a saddle of the blurred image; edges give ~0 and
//!    blobs a positive determinant). Local maxima (7x7 non-maximum suppression) above
//!    [`RESPONSE_FRACTION`] of the strongest are the candidates.
//! 2. Each candidate must pass a ring test: on a circle of radius [`RING_RADIUS_PX`] the blurred image
//!    has exactly four dark/bright arcs whose boundaries pair into two straight lines through the centre
//!    (the two board edges crossing there). Those edge directions are kept.
//! 3. Grid growing: from a seed candidate the four neighbours along its two edge lines and the four
//!    diagonal ones make a 3x3 grid; the grid then grows by whole rows and columns, each new corner
//!    predicted by extrapolating its row or column and matched to the nearest candidate; the squares of
//!    a new row must alternate dark/bright like a checkerboard. The largest grid over several seeds wins.
//! 4. The grid must be exactly `cols x rows` (either way round); it is then labelled by the rule below
//!    and every corner is refined to sub-pixel precision by [`refine_corner`] (the gradient-orthogonality
//!    iteration of OpenCV's `cornerSubPix`: 11x11 window, stop at 1e-4 px change or 30 iterations).
//!    [`BoardOptions`] sets the window: the default 11x11 (OpenCV `winSize = (5, 5)`), shrunk when squares
//!    are small, or [`BoardOptions::opencv_tutorial`], the 23x23 window of OpenCV's `winSize = (11, 11)`
//!    that the shared data's OpenCV reference numbers were made with.
//!
//! Labelling rule (gives every view of one board the same labels, and the same as OpenCV's
//! `findChessboardCorners` on the OpenCV sample images): corners are returned row by row, each row holding
//! `cols` corners (index `r * cols + c`). Of the labellings of the found grid with that shape:
//! - keep those that are right-handed in the image: turning from the row direction (corner 0 -> 1) to the
//!   column direction (corner 0 -> `cols`) is clockwise on screen (image x right, y down), as it is for a
//!   board seen from its printed side;
//! - of those, keep the ones where the square between corners 0, 1, `cols`, `cols + 1` is dark, if that
//!   tells them apart (it does whenever `cols + rows` is odd, e.g. 9x6);
//! - of what is left, corner 0 is the one highest in the image (smallest y, then smallest x).

use nalgebra::{Point2, Vector2};

use crate::image::GrayImage;

/// Blur of the response image, pixels (the saddle response is scale-free for an ideal X-junction, so one
/// scale serves squares from ~8 px up).
pub const BLUR_SIGMA_PX: f64 = 1.5;
/// Candidates must reach this fraction of the strongest saddle response (square root of it, so it is a
/// contrast ratio: corners down to 1/20 of the best corner's contrast are kept).
pub const RESPONSE_FRACTION: f64 = 0.05;
/// Radius of the ring test, pixels.
pub const RING_RADIUS_PX: f64 = 5.0;
/// Half-width of the sub-pixel refinement window (11x11, as OpenCV's samples use).
pub const SUBPIX_HALF_WINDOW: usize = 5;
/// Sub-pixel refinement stops when the update is below this, pixels.
pub const SUBPIX_EPS_PX: f64 = 1e-4;
/// Sub-pixel refinement stops after this many iterations.
pub const SUBPIX_MAX_ITER: usize = 30;

const MAX_CANDIDATES: usize = 1000;
const MAX_SEEDS: usize = 60;
/// Minimum grey-level contrast (bright - dark) of a ring and of the seed's squares.
const MIN_CONTRAST: f64 = 10.0;

/// Why a board was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoardError {
    /// No checkerboard structure at all.
    #[error(
        "no checkerboard visible ({candidates} corner-like points, no grid of them); check that the whole board is \
         in view, in focus and lit evenly"
    )]
    NotVisible {
        /// How many points passed the corner test.
        candidates: usize,
    },
    /// A checkerboard grid was found, but not of the requested size.
    #[error(
        "found a {}x{} grid of inner corners, expected {}x{} -- check --pattern (inner corners, not squares) \
         and that the whole board is in view", found.0, found.1, expected.0, expected.1
    )]
    WrongSize {
        /// Size found, (cols, rows), oriented like `expected` where possible.
        found: (usize, usize),
        /// Size asked for, (cols, rows).
        expected: (usize, usize),
    },
    /// The pattern or image cannot hold a board.
    #[error("invalid board search: {0}")]
    Invalid(String),
}

/// A float image with clamped-edge access.
struct Plane {
    w: usize,
    h: usize,
    d: Vec<f32>,
}

impl Plane {
    fn from_gray(img: &GrayImage) -> Plane {
        Plane { w: img.width, h: img.height, d: img.data.iter().map(|&v| f32::from(v)).collect() }
    }

    fn px(&self, x: isize, y: isize) -> f32 {
        let xi = x.clamp(0, self.w as isize - 1) as usize;
        let yi = y.clamp(0, self.h as isize - 1) as usize;
        self.d[yi * self.w + xi]
    }

    /// Bilinear interpolation, edges replicated.
    fn sample(&self, x: f64, y: f64) -> f64 {
        let x0 = x.floor();
        let y0 = y.floor();
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let a = f64::from(self.px(xi, yi));
        let b = f64::from(self.px(xi + 1, yi));
        let c = f64::from(self.px(xi, yi + 1));
        let d = f64::from(self.px(xi + 1, yi + 1));
        (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
    }

    fn blur(&self, sigma: f64) -> Plane {
        let r = (3.0 * sigma).ceil() as isize;
        let mut k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
        let s: f32 = k.iter().sum();
        k.iter_mut().for_each(|v| *v /= s);
        let (w, h) = (self.w, self.h);
        let mut tmp = vec![0f32; w * h];
        for y in 0..h {
            let row = &self.d[y * w..(y + 1) * w];
            for x in 0..w {
                let mut acc = 0f32;
                if x as isize >= r && (x as isize) + r < w as isize {
                    let base = x - r as usize;
                    for (i, kv) in k.iter().enumerate() {
                        acc += kv * row[base + i];
                    }
                } else {
                    for (i, kv) in k.iter().enumerate() {
                        let xx = (x as isize + i as isize - r).clamp(0, w as isize - 1) as usize;
                        acc += kv * row[xx];
                    }
                }
                tmp[y * w + x] = acc;
            }
        }
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for (i, kv) in k.iter().enumerate() {
                let yy = (y as isize + i as isize - r).clamp(0, h as isize - 1) as usize;
                let src = &tmp[yy * w..(yy + 1) * w];
                let dst = &mut out[y * w..(y + 1) * w];
                for (o, s) in dst.iter_mut().zip(src) {
                    *o += kv * s;
                }
            }
        }
        Plane { w, h, d: out }
    }
}

/// A corner candidate that passed the ring test.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    p: Point2<f64>,
    /// Directions (angles mod pi) of the two edge lines through the corner.
    lines: [f64; 2],
}

/// Saddle-response local maxima, strongest first.
fn saddle_candidates(blurred: &Plane) -> Vec<(Point2<f64>, f64)> {
    let (w, h) = (blurred.w, blurred.h);
    let mut resp = vec![0f32; w * h];
    let mut max_r = 0f32;
    for y in 2..h.saturating_sub(2) {
        for x in 2..w.saturating_sub(2) {
            let i = y * w + x;
            let c = blurred.d[i];
            let lxx = blurred.d[i + 1] - 2.0 * c + blurred.d[i - 1];
            let lyy = blurred.d[i + w] - 2.0 * c + blurred.d[i - w];
            let lxy =
                0.25 * (blurred.d[i + w + 1] - blurred.d[i + w - 1] - blurred.d[i - w + 1] + blurred.d[i - w - 1]);
            let r = lxy * lxy - lxx * lyy;
            if r > 0.0 {
                let s = r.sqrt();
                resp[i] = s;
                max_r = max_r.max(s);
            }
        }
    }
    // An ideal corner of contrast A gives s = A / (pi sigma^2); 1.0 is A ~ 7 grey levels at sigma 1.5.
    let thr = (f64::from(max_r) * RESPONSE_FRACTION).max(1.0) as f32;
    let nms = 3isize;
    let mut out = Vec::new();
    for y in 3..h.saturating_sub(3) {
        for x in 3..w.saturating_sub(3) {
            let v = resp[y * w + x];
            if v < thr {
                continue;
            }
            // Cheap 3x3 test first: most pixels above the threshold sit on a slope.
            let i = y * w + x;
            if resp[i - 1] > v || resp[i + 1] > v || resp[i - w] > v || resp[i + w] > v {
                continue;
            }
            let mut is_max = true;
            'win: for dy in -nms..=nms {
                for dx in -nms..=nms {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let (xx, yy) = (x as isize + dx, y as isize + dy);
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let o = resp[yy as usize * w + xx as usize];
                    // Strict against earlier pixels, non-strict against later ones: one winner per plateau.
                    let earlier = dy < 0 || (dy == 0 && dx < 0);
                    if o > v || (earlier && o >= v) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                // Quadratic peak interpolation of the response.
                let f =
                    |dx: isize, dy: isize| f64::from(resp[(y as isize + dy) as usize * w + (x as isize + dx) as usize]);
                let (c, l, r, u, d) = (f(0, 0), f(-1, 0), f(1, 0), f(0, -1), f(0, 1));
                let ox = if (l - 2.0 * c + r).abs() > 1e-9 {
                    (0.5 * (l - r) / (l - 2.0 * c + r)).clamp(-0.5, 0.5)
                } else {
                    0.0
                };
                let oy = if (u - 2.0 * c + d).abs() > 1e-9 {
                    (0.5 * (u - d) / (u - 2.0 * c + d)).clamp(-0.5, 0.5)
                } else {
                    0.0
                };
                out.push((Point2::new(x as f64 + ox, y as f64 + oy), f64::from(v)));
            }
        }
    }
    out.sort_by(|a, b| b.1.total_cmp(&a.1));
    out.truncate(MAX_CANDIDATES);
    out
}

/// Ring test: four alternating arcs whose boundaries form two lines through `p`. Returns the two line
/// directions (angles mod pi).
fn ring_test(img: &Plane, p: &Point2<f64>, radius: f64) -> Option<[f64; 2]> {
    const N: usize = 32;
    let mut s = [0f64; N];
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (k, v) in s.iter_mut().enumerate() {
        let a = std::f64::consts::TAU * k as f64 / N as f64;
        *v = img.sample(p.x + radius * a.cos(), p.y + radius * a.sin());
        lo = lo.min(*v);
        hi = hi.max(*v);
    }
    if hi - lo < MIN_CONTRAST {
        return None;
    }
    let thr = 0.5 * (lo + hi);
    let mut trans = [0f64; 4];
    let mut idx = [0usize; 4];
    let mut n = 0;
    for k in 0..N {
        let (a, b) = (s[k] - thr, s[(k + 1) % N] - thr);
        if (a >= 0.0) != (b >= 0.0) {
            if n == 4 {
                return None;
            }
            let f = a / (a - b);
            trans[n] = std::f64::consts::TAU * (k as f64 + f) / N as f64;
            idx[n] = k;
            n += 1;
        }
    }
    if n != 4 {
        return None;
    }
    // Every arc at least 3 samples (~34 degrees): rejects noise and thin lines.
    for i in 0..4 {
        let len = (idx[(i + 1) % 4] + N - idx[i]) % N;
        if len < 3 {
            return None;
        }
    }
    let pi = std::f64::consts::PI;
    let mut lines = [0f64; 2];
    for (i, line) in lines.iter_mut().enumerate() {
        let (t0, t2) = (trans[i], trans[i + 2]);
        let gap = (t2 - t0 - pi).abs();
        // Opposite boundaries of a straight edge through the centre are pi apart; 0.45 rad allows for the
        // candidate being ~1.5 px off the true corner at radius 5 px.
        if gap > 0.45 {
            return None;
        }
        let (sx, cx) = ((2.0 * t0).sin() + (2.0 * t2).sin(), (2.0 * t0).cos() + (2.0 * t2).cos());
        *line = 0.5 * sx.atan2(cx);
    }
    // The two edges must cross at a real angle (> 20 degrees).
    if line_angle_diff(lines[0], lines[1]) < 0.35 {
        return None;
    }
    Some(lines)
}

/// Difference of two line directions (angles mod pi), in [0, pi/2].
fn line_angle_diff(a: f64, b: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let d = (a - b).rem_euclid(pi);
    d.min(pi - d)
}

/// A rectangular grid of candidate indices, `cell[j][i]` (row j, column i).
struct Grid {
    cell: Vec<Vec<usize>>,
    /// Whether the square whose top-left corner is cell (0, 0) is dark.
    dark00: bool,
    /// Bright minus dark grey level of the seed's squares.
    contrast: f64,
}

impl Grid {
    fn nx(&self) -> usize {
        self.cell.first().map_or(0, Vec::len)
    }
    fn ny(&self) -> usize {
        self.cell.len()
    }
}

struct Detector<'a> {
    blurred: &'a Plane,
    cands: Vec<Candidate>,
    used: Vec<bool>,
}

impl Detector<'_> {
    fn pos(&self, i: usize) -> Point2<f64> {
        self.cands[i].p
    }

    /// Nearest unused candidate within `radius` of `p`, not in `exclude`.
    fn nearest(&self, p: &Point2<f64>, radius: f64, exclude: &[usize]) -> Option<usize> {
        let mut best = None;
        let mut best_d = radius * radius;
        for (k, c) in self.cands.iter().enumerate() {
            if self.used[k] || exclude.contains(&k) {
                continue;
            }
            let d = (c.p - p).norm_squared();
            if d < best_d {
                best_d = d;
                best = Some(k);
            }
        }
        best
    }

    /// Nearest candidate from `from` in direction `dir` (within 15 degrees) with edge lines similar to its own.
    fn neighbour_along(&self, from: usize, dir: &Vector2<f64>, exclude: &[usize]) -> Option<usize> {
        let c = &self.cands[from];
        let cos_tol = (15f64).to_radians().cos();
        let mut best = None;
        let mut best_d = f64::INFINITY;
        for (k, q) in self.cands.iter().enumerate() {
            if k == from || self.used[k] || exclude.contains(&k) {
                continue;
            }
            let d = q.p - c.p;
            let n = d.norm();
            if n < 4.0 || n >= best_d {
                continue;
            }
            if d.dot(dir) / n < cos_tol {
                continue;
            }
            // Perspective bends a neighbour's edges a little; 25 degrees is generous.
            let tol = 0.45;
            let same = (line_angle_diff(q.lines[0], c.lines[0]) < tol && line_angle_diff(q.lines[1], c.lines[1]) < tol)
                || (line_angle_diff(q.lines[0], c.lines[1]) < tol && line_angle_diff(q.lines[1], c.lines[0]) < tol);
            if !same {
                continue;
            }
            best_d = n;
            best = Some(k);
        }
        best
    }

    /// Whether direction `d` from candidate `k` runs along one of its edge lines (within 15 degrees).
    fn on_edge_line(&self, k: usize, d: &Vector2<f64>) -> bool {
        self.on_edge_line_of(&self.cands[k], d)
    }

    fn on_edge_line_of(&self, c: &Candidate, d: &Vector2<f64>) -> bool {
        let a = d.y.atan2(d.x);
        // Edge directions from the ring are good to a few degrees; lens distortion bends a grid line
        // between neighbours by a few more.
        let tol = 15f64.to_radians();
        line_angle_diff(a, c.lines[0]) < tol || line_angle_diff(a, c.lines[1]) < tol
    }

    fn square_value(&self, corners: [Point2<f64>; 4]) -> f64 {
        let c = Point2::from((corners[0].coords + corners[1].coords + corners[2].coords + corners[3].coords) / 4.0);
        self.blurred.sample(c.x, c.y)
    }

    /// A 3x3 grid around `seed`, or `None`.
    fn seed_grid(&self, seed: usize) -> Option<Grid> {
        let c = self.cands[seed];
        let e1 = Vector2::new(c.lines[0].cos(), c.lines[0].sin());
        let e2 = Vector2::new(c.lines[1].cos(), c.lines[1].sin());
        let mut ex = vec![seed];
        let right = self.neighbour_along(seed, &e1, &ex)?;
        ex.push(right);
        let left = self.neighbour_along(seed, &-e1, &ex)?;
        ex.push(left);
        let down = self.neighbour_along(seed, &e2, &ex)?;
        ex.push(down);
        let up = self.neighbour_along(seed, &-e2, &ex)?;
        ex.push(up);
        let p0 = c.p;
        let (dr, dl, dd, du) = (
            (self.pos(right) - p0).norm(),
            (self.pos(left) - p0).norm(),
            (self.pos(down) - p0).norm(),
            (self.pos(up) - p0).norm(),
        );
        let ratio_ok = |a: f64, b: f64| a / b < 2.0 && b / a < 2.0;
        if !ratio_ok(dr, dl) || !ratio_ok(dd, du) {
            return None;
        }
        let step = dr.min(dl).min(dd).min(du);
        let diag = |a: usize, b: usize, ex: &mut Vec<usize>| -> Option<usize> {
            let pred = self.pos(a) + (self.pos(b) - p0);
            let k = self.nearest(&pred, 0.4 * step, ex)?;
            ex.push(k);
            Some(k)
        };
        let ur = diag(up, right, &mut ex)?;
        let ul = diag(up, left, &mut ex)?;
        let dr_ = diag(down, right, &mut ex)?;
        let dl_ = diag(down, left, &mut ex)?;
        let cell = vec![vec![ul, up, ur], vec![left, seed, right], vec![dl_, down, dr_]];
        // Squares: (0,0) and (1,1) one colour, (1,0) and (0,1) the other.
        let sq = |j: usize, i: usize| {
            self.square_value([
                self.pos(cell[j][i]),
                self.pos(cell[j][i + 1]),
                self.pos(cell[j + 1][i]),
                self.pos(cell[j + 1][i + 1]),
            ])
        };
        let (a, b, c2, d) = (sq(0, 0), sq(1, 1), sq(0, 1), sq(1, 0));
        let contrast;
        let dark00;
        if a.max(b) + MIN_CONTRAST < c2.min(d) {
            dark00 = true;
            contrast = 0.5 * (c2 + d - a - b);
        } else if c2.max(d) + MIN_CONTRAST < a.min(b) {
            dark00 = false;
            contrast = 0.5 * (a + b - c2 - d);
        } else {
            return None;
        }
        Some(Grid { cell, dark00, contrast })
    }

    /// Extrapolate a line of points one step beyond its last element.
    fn predict(pts: &[Point2<f64>]) -> (Point2<f64>, f64) {
        let n = pts.len();
        let step = (pts[n - 1] - pts[n - 2]).norm();
        let pred = if n >= 3 {
            // Quadratic: follows the changing spacing of a board seen in perspective.
            Point2::from(3.0 * pts[n - 1].coords - 3.0 * pts[n - 2].coords + pts[n - 3].coords)
        } else {
            Point2::from(2.0 * pts[n - 1].coords - pts[n - 2].coords)
        };
        (pred, step)
    }

    /// Try to add a column at the right (`front == false`) or left of the grid, given as rows; returns the
    /// new column.
    fn grow_columns(&self, cell: &[Vec<usize>], front: bool) -> Option<Vec<usize>> {
        let mut new = Vec::with_capacity(cell.len());
        for row in cell {
            // The last (up to) three points of the row, running towards the side being grown.
            let pts: Vec<Point2<f64>> = if front {
                row.iter().take(3).rev().map(|&k| self.pos(k)).collect()
            } else {
                row.iter().skip(row.len().saturating_sub(3)).map(|&k| self.pos(k)).collect()
            };
            let (pred, step) = Self::predict(&pts);
            let k = self.nearest(&pred, 0.35 * step, &new)?;
            // The new corner must continue the row: spacing like the last step, and on the edge line that
            // both the last corner and the new one see (a board's grid lines are its edges).
            let last = pts[pts.len() - 1];
            let d = self.pos(k) - last;
            let ratio = d.norm() / step;
            if !(0.6..1.6).contains(&ratio)
                || !self.on_edge_line(k, &d)
                || !self.on_edge_line_of(&self.cands[pts_last_idx(row, front)], &d)
            {
                return None;
            }
            new.push(k);
        }
        // Along the new column, consecutive corners must lie on each other's edge lines too.
        for w in new.windows(2) {
            let d = self.pos(w[1]) - self.pos(w[0]);
            if !self.on_edge_line(w[0], &d) || !self.on_edge_line(w[1], &d) {
                return None;
            }
        }
        Some(new)
    }
}

/// Index of the last corner of `row` towards the side being grown.
fn pts_last_idx(row: &[usize], front: bool) -> usize {
    if front {
        row[0]
    } else {
        row[row.len() - 1]
    }
}

fn transpose(cell: &[Vec<usize>]) -> Vec<Vec<usize>> {
    let nx = cell.first().map_or(0, Vec::len);
    (0..nx).map(|i| cell.iter().map(|row| row[i]).collect()).collect()
}

impl Detector<'_> {
    /// Grow `g` by whole rows and columns while that works.
    fn grow(&mut self, g: &mut Grid, max_side: usize) {
        for &k in g.cell.iter().flatten() {
            self.used[k] = true;
        }
        loop {
            let mut changed = false;
            for side in 0..4 {
                let (transposed, front) = (side >= 2, side % 2 == 1);
                let cell = if transposed { transpose(&g.cell) } else { g.cell.clone() };
                let n_along = cell.first().map_or(0, Vec::len);
                if n_along >= max_side {
                    continue;
                }
                let Some(col) = self.grow_columns(&cell, front) else { continue };
                // Colour check of the new squares against their neighbours one step inside.
                let ok = (0..cell.len() - 1).all(|j| {
                    let (inner, outer) = if front { (1, 0) } else { (n_along - 2, n_along - 1) };
                    let old = self.square_value([
                        self.pos(cell[j][inner]),
                        self.pos(cell[j][outer]),
                        self.pos(cell[j + 1][inner]),
                        self.pos(cell[j + 1][outer]),
                    ]);
                    let newv = self.square_value([
                        self.pos(cell[j][outer]),
                        self.pos(col[j]),
                        self.pos(cell[j + 1][outer]),
                        self.pos(col[j + 1]),
                    ]);
                    // Parity of the old square (in grid coords) tells whether it is dark.
                    let (oi, oj) = if transposed { (j, inner.min(outer)) } else { (inner.min(outer), j) };
                    let old_dark = g.dark00 == ((oi + oj) % 2 == 0);
                    let d = if old_dark { newv - old } else { old - newv };
                    d > 0.3 * g.contrast
                });
                if !ok {
                    continue;
                }
                let mut cell = cell;
                for (row, k) in cell.iter_mut().zip(&col) {
                    if front {
                        row.insert(0, *k);
                    } else {
                        row.push(*k);
                    }
                    self.used[*k] = true;
                }
                if front {
                    g.dark00 = !g.dark00;
                }
                g.cell = if transposed { transpose(&cell) } else { cell };
                changed = true;
            }
            if !changed {
                break;
            }
        }
    }
}

/// Rows of raw corner points, and whether the square at grid (0, 0) is dark.
type FoundGrid = (Vec<Vec<Point2<f64>>>, bool);

/// The raw (unrefined) corner grid of the best checkerboard found, as rows of points, plus whether the
/// square at grid (0, 0) is dark; and the number of candidates that passed the corner test.
fn find_grid(img: &GrayImage, max_side: usize) -> (Option<FoundGrid>, usize) {
    let plane = Plane::from_gray(img);
    let blurred = plane.blur(BLUR_SIGMA_PX);
    let raw = saddle_candidates(&blurred);
    let cands: Vec<Candidate> = raw
        .iter()
        .filter_map(|(p, _)| ring_test(&blurred, p, RING_RADIUS_PX).map(|lines| Candidate { p: *p, lines }))
        .collect();
    let n_cands = cands.len();
    let mut det = Detector { blurred: &blurred, used: vec![false; cands.len()], cands };
    let mut best: Option<Grid> = None;
    let mut tried = 0;
    for seed in 0..det.cands.len() {
        if tried >= MAX_SEEDS {
            break;
        }
        if det.used[seed] {
            continue;
        }
        tried += 1;
        let Some(mut g) = det.seed_grid(seed) else { continue };
        let saved = det.used.clone();
        det.grow(&mut g, max_side);
        let n = g.nx() * g.ny();
        if best.as_ref().is_none_or(|b| n > b.nx() * b.ny()) {
            best = Some(g);
        } else {
            det.used = saved;
        }
    }
    let grid = best.map(|g| {
        let pts = g.cell.iter().map(|row| row.iter().map(|&k| det.cands[k].p).collect()).collect();
        (pts, g.dark00)
    });
    (grid, n_cands)
}

/// Options of [`detect_corners_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardOptions {
    /// Half-width of the sub-pixel refinement window: the window is `2 h + 1` pixels wide. OpenCV's
    /// `cornerSubPix(winSize = (h, h))` takes this same half-width.
    pub subpix_half_window: usize,
    /// Shrink the window when the squares are so small that it would reach the neighbouring corners
    /// (OpenCV does not; a window over a neighbour's edges biases the corner).
    pub clamp_window_to_squares: bool,
}

impl Default for BoardOptions {
    /// An 11x11 window (`h = 5`, OpenCV `winSize = (5, 5)`), shrunk for small squares: the most
    /// accurate corners (on OpenCV's sample images the calibration RMS is 0.195 px).
    fn default() -> Self {
        BoardOptions { subpix_half_window: SUBPIX_HALF_WINDOW, clamp_window_to_squares: true }
    }
}

impl BoardOptions {
    /// OpenCV's tutorial and sample settings, `cornerSubPix(winSize = (11, 11))`: a 23x23 window,
    /// never shrunk. Reproduces OpenCV's published-style numbers (left set RMS 0.409 px), at the cost
    /// of corners biased by neighbouring edges when squares are under ~24 px.
    pub fn opencv_tutorial() -> Self {
        BoardOptions { subpix_half_window: 11, clamp_window_to_squares: false }
    }
}

/// Detect the inner corners of a `pattern = (cols, rows)` checkerboard (e.g. `(9, 6)`), labelled by the
/// module's rule and refined to sub-pixel precision, with the default [`BoardOptions`].
pub fn detect_corners(img: &GrayImage, pattern: (usize, usize)) -> Result<Vec<Point2<f64>>, BoardError> {
    detect_corners_with(img, pattern, &BoardOptions::default())
}

/// [`detect_corners`] with explicit options.
pub fn detect_corners_with(
    img: &GrayImage,
    pattern: (usize, usize),
    opts: &BoardOptions,
) -> Result<Vec<Point2<f64>>, BoardError> {
    let (cols, rows) = pattern;
    if cols < 3 || rows < 3 {
        return Err(BoardError::Invalid(format!(
            "pattern {cols}x{rows}: a board needs at least 3x3 inner corners (count inner corners, not squares)"
        )));
    }
    if img.width < 16 || img.height < 16 || img.data.len() != img.width * img.height {
        return Err(BoardError::Invalid(format!(
            "image {}x{} with {} pixels is too small or inconsistent",
            img.width,
            img.height,
            img.data.len()
        )));
    }
    let max_side = cols.max(rows) + 4;
    let (grid, n_cands) = find_grid(img, max_side);
    let Some((pts, dark00)) = grid else { return Err(BoardError::NotVisible { candidates: n_cands }) };
    let (ny, nx) = (pts.len(), pts.first().map_or(0, Vec::len));
    let labelled = label(&pts, dark00, cols, rows).ok_or({
        let found = if (cols >= rows) == (nx >= ny) { (nx, ny) } else { (ny, nx) };
        BoardError::WrongSize { found, expected: pattern }
    })?;
    let mut hw = opts.subpix_half_window.max(1);
    if opts.clamp_window_to_squares {
        // Keep the window inside the squares around the corner (half the smallest spacing, less 1 px).
        let min_step = min_spacing(&labelled, cols);
        hw = hw.min(((min_step * 0.5).floor() as usize).saturating_sub(1)).max(2);
    }
    let plane = Plane::from_gray(img);
    Ok(labelled.iter().map(|p| refine_on(&plane, p, hw, SUBPIX_MAX_ITER, SUBPIX_EPS_PX)).collect())
}

fn min_spacing(pts: &[Point2<f64>], cols: usize) -> f64 {
    let mut m = f64::INFINITY;
    for (k, p) in pts.iter().enumerate() {
        if (k + 1) % cols != 0 {
            m = m.min((pts[k + 1] - p).norm());
        }
        if k + cols < pts.len() {
            m = m.min((pts[k + cols] - p).norm());
        }
    }
    m
}

/// Label a found grid (rows of points; `dark00` = the square at (0,0) is dark) as a `cols x rows` board.
fn label(pts: &[Vec<Point2<f64>>], dark00: bool, cols: usize, rows: usize) -> Option<Vec<Point2<f64>>> {
    let (ny, nx) = (pts.len(), pts.first().map_or(0, Vec::len));
    // The 8 symmetries of the index rectangle: (transpose, flip i, flip j).
    let mut options: Vec<(Vec<Point2<f64>>, bool)> = Vec::new();
    for tr in [false, true] {
        let (w, h) = if tr { (ny, nx) } else { (nx, ny) };
        if (w, h) != (cols, rows) {
            continue;
        }
        for fi in [false, true] {
            for fj in [false, true] {
                let mut out = Vec::with_capacity(cols * rows);
                for r in 0..rows {
                    for c in 0..cols {
                        let (a, b) = (if fi { cols - 1 - c } else { c }, if fj { rows - 1 - r } else { r });
                        let (i, j) = if tr { (b, a) } else { (a, b) };
                        out.push(pts[j][i]);
                    }
                }
                // Source grid index of the square at output square (0, 0): its top-left corner.
                let (a0, b0) = (if fi { cols - 2 } else { 0 }, if fj { rows - 2 } else { 0 });
                let (i0, j0) = if tr { (b0, a0) } else { (a0, b0) };
                let dark = dark00 == ((i0 + j0) % 2 == 0);
                let u = out[1] - out[0];
                let v = out[cols] - out[0];
                if u.x * v.y - u.y * v.x > 0.0 {
                    options.push((out, dark));
                }
            }
        }
    }
    if options.iter().any(|o| o.1) && options.iter().any(|o| !o.1) {
        options.retain(|o| o.1);
    }
    options.into_iter().map(|o| o.0).min_by(|a, b| a[0].y.total_cmp(&b[0].y).then(a[0].x.total_cmp(&b[0].x)))
}

/// Refine one corner to sub-pixel precision: the point where every image gradient in a Gaussian-weighted
/// `(2 hw + 1)^2` window is orthogonal to the vector from the point to the gradient's pixel (an X-junction
/// satisfies this exactly), iterated from `start` until the update is below `eps` px or `max_iter`
/// iterations. Returns `start` if the estimate runs more than `hw` px away (as OpenCV's `cornerSubPix`).
pub fn refine_corner(img: &GrayImage, start: &Point2<f64>, hw: usize, max_iter: usize, eps: f64) -> Point2<f64> {
    if img.width == 0 || img.height == 0 || img.data.len() != img.width * img.height || hw == 0 {
        return *start;
    }
    if !(start.x.is_finite() && start.y.is_finite()) {
        return *start;
    }
    refine_on(&Plane::from_gray(img), start, hw, max_iter, eps)
}

fn refine_on(img: &Plane, start: &Point2<f64>, hw: usize, max_iter: usize, eps: f64) -> Point2<f64> {
    let hw_i = hw as isize;
    let n = 2 * hw + 1;
    let weights: Vec<f64> = (0..n * n)
        .map(|k| {
            let (dx, dy) = ((k % n) as f64 - hw as f64, (k / n) as f64 - hw as f64);
            let (x, y) = (dx / hw as f64, dy / hw as f64);
            (-(x * x + y * y)).exp()
        })
        .collect();
    let m = n + 2;
    let mut patch = vec![0f64; m * m];
    let mut c = *start;
    for _ in 0..max_iter {
        for (k, v) in patch.iter_mut().enumerate() {
            let (dx, dy) = ((k % m) as isize - hw_i - 1, (k / m) as isize - hw_i - 1);
            *v = img.sample(c.x + dx as f64, c.y + dy as f64);
        }
        let (mut a, mut b, mut cc, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for yy in 0..n {
            for xx in 0..n {
                let pi = (yy + 1) * m + xx + 1;
                let gx = 0.5 * (patch[pi + 1] - patch[pi - 1]);
                let gy = 0.5 * (patch[pi + m] - patch[pi - m]);
                let w = weights[yy * n + xx];
                let (gxx, gxy, gyy) = (gx * gx * w, gx * gy * w, gy * gy * w);
                let (px, py) = (xx as f64 - hw as f64, yy as f64 - hw as f64);
                a += gxx;
                b += gxy;
                cc += gyy;
                b1 += gxx * px + gxy * py;
                b2 += gxy * px + gyy * py;
            }
        }
        let det = a * cc - b * b;
        if det.abs() <= 1e-12 * (a * cc).abs().max(1e-300) {
            break;
        }
        let sx = (cc * b1 - b * b2) / det;
        let sy = (a * b2 - b * b1) / det;
        let next = Point2::new(c.x + sx, c.y + sy);
        let moved = (next - c).norm();
        c = next;
        if moved < eps {
            break;
        }
    }
    if (c.x - start.x).abs() > hw as f64 || (c.y - start.y).abs() > hw as f64 || !c.x.is_finite() || !c.y.is_finite() {
        return *start;
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};

    /// First and last corner of every OpenCV sample image from OpenCV itself (opencv-python 4.10.0:
    /// findChessboardCorners with ADAPTIVE_THRESH + NORMALIZE_IMAGE, then cornerSubPix winSize (5, 5),
    /// criteria (EPS + COUNT, 30, 1e-4)), run on these files for this test.
    const OPENCV_FIRST_LAST: [(&str, [f64; 2], [f64; 2]); 26] = [
        ("left01", [244.4274, 94.1646], [510.3763, 266.2278]),
        ("left02", [256.2426, 357.2372], [540.0083, 133.1381]),
        ("left03", [277.2371, 72.2700], [544.6691, 390.7115]),
        ("left04", [188.6277, 130.6070], [521.9905, 338.1370]),
        ("left05", [436.2596, 49.7000], [288.6936, 431.7229]),
        ("left06", [588.9870, 138.8365], [390.2010, 387.1949]),
        ("left07", [368.9453, 137.7174], [151.6420, 334.5770]),
        ("left08", [470.7705, 92.6629], [184.5865, 370.7669]),
        ("left09", [219.1596, 85.8098], [469.2106, 313.9226]),
        ("left11", [413.6434, 65.9910], [301.6285, 429.7939]),
        ("left12", [423.3303, 71.0773], [198.5886, 408.6996]),
        ("left13", [402.2800, 72.3999], [311.8928, 374.2201]),
        ("left14", [416.3685, 57.4304], [279.7356, 422.7923]),
        ("right01", [127.9020, 110.3449], [381.4324, 279.4210]),
        ("right02", [127.1227, 366.5215], [328.3631, 140.4199]),
        ("right03", [133.2753, 89.5663], [362.9530, 410.8029]),
        ("right04", [58.5764, 148.8525], [352.2243, 354.6756]),
        ("right05", [288.3480, 59.2867], [101.0405, 435.7332]),
        ("right06", [460.5481, 144.7630], [270.7674, 400.0791]),
        ("right07", [242.4160, 150.1151], [49.7810, 343.3881]),
        ("right08", [321.5259, 100.6073], [41.6891, 376.1833]),
        ("right09", [65.1541, 106.5705], [343.3800, 327.9246]),
        ("right11", [272.9090, 76.5682], [146.4182, 437.2156]),
        ("right12", [276.3161, 81.4857], [40.8269, 411.4937]),
        ("right13", [240.0762, 84.4150], [193.6172, 385.1447]),
        ("right14", [265.1734, 68.1126], [135.3440, 429.7849]),
    ];

    fn load(name: &str) -> Option<GrayImage> {
        let dir = crate::formats::require_reference_data()?;
        let bytes = std::fs::read(dir.join("calib/opencv_samples_data").join(name)).ok()?;
        GrayImage::decode(&bytes).ok()
    }

    /// All 26 OpenCV sample images: the 9x6 board is found, labelled as OpenCV labels it (first and last
    /// corner within 0.02 px of OpenCV's: our refinement is the same iteration, measured differences
    /// are < 0.01 px), and fast. Ordering consistency across views is checked again by the calibration
    /// tests (a mislabelled view would add pixels of RMS).
    #[test]
    fn finds_all_opencv_sample_boards() {
        let mut times = Vec::new();
        for (name, first, last) in OPENCV_FIRST_LAST {
            let Some(img) = load(&format!("{name}.jpg")) else { return };
            // Best of three runs: the algorithm's cost, not the scheduler's on a busy machine.
            let mut ms = f64::INFINITY;
            for _ in 0..3 {
                let t = std::time::Instant::now();
                let r = detect_corners(&img, (9, 6));
                ms = ms.min(t.elapsed().as_secs_f64() * 1e3);
                std::hint::black_box(r).ok();
            }
            let c = detect_corners(&img, (9, 6)).unwrap_or_else(|e| panic!("{name}: {e}"));
            times.push(ms);
            eprintln!("{name}: {ms:.2} ms");
            assert_eq!(c.len(), 54);
            assert!((c[0] - Point2::from(first)).norm() < 0.02, "{name}: first {} vs {first:?}", c[0]);
            assert!((c[53] - Point2::from(last)).norm() < 0.02, "{name}: last {} vs {last:?}", c[53]);
            // The rule itself: right-handed, square 0 dark.
            let (u, v) = (c[1] - c[0], c[9] - c[0]);
            assert!(u.x * v.y - u.y * v.x > 0.0, "{name}: left-handed");
            let sq0 = Point2::from((c[0].coords + c[1].coords + c[9].coords + c[10].coords) / 4.0);
            let sq1 = Point2::from((c[1].coords + c[2].coords + c[10].coords + c[11].coords) / 4.0);
            let px = |p: Point2<f64>| img.get(p.x.round() as usize, p.y.round() as usize).unwrap();
            assert!(px(sq0) < px(sq1), "{name}: square 0 must be the dark one");
            // The OpenCV-tutorial window finds the same board.
            // (Its 23x23 window moves corners of small squares by up to ~6 px, in OpenCV too, so only
            // the labelling is compared: corner 0 is nearest the same corner.)
            let c2 = detect_corners_with(&img, (9, 6), &BoardOptions::opencv_tutorial()).unwrap();
            let nearest = (0..54).min_by(|&a, &b| (c[a] - c2[0]).norm().total_cmp(&(c[b] - c2[0]).norm()));
            assert_eq!(nearest, Some(0), "{name}");
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        eprintln!("detection: median {median:.2} ms, max {:.2} ms per 640x480 image", times[times.len() - 1]);
        // Measured ~10 ms in release on an idle core; 50 ms is the budget (and room for a loaded
        // machine). Debug builds are many times slower, so only release is held to it.
        if !cfg!(debug_assertions) {
            assert!(median < 50.0, "median detection time {median} ms");
        }
    }

    /// The real 9x6 board searched as 10x6 (and 9x7): a wrong-size error that names the size found.
    #[test]
    fn wrong_pattern_names_the_size_found() {
        let Some(img) = load("left01.jpg") else { return };
        let e = detect_corners(&img, (10, 6)).unwrap_err();
        assert_eq!(e, BoardError::WrongSize { found: (9, 6), expected: (10, 6) });
        let msg = e.to_string();
        assert!(msg.starts_with("found a 9x6 grid of inner corners, expected 10x6 -- check --pattern"), "{msg}");
        let e = detect_corners(&img, (9, 7)).unwrap_err();
        assert_eq!(e, BoardError::WrongSize { found: (9, 6), expected: (9, 7) });
        // Transposed pattern: the same board labelled as 6 columns x 9 rows.
        let c = detect_corners(&img, (6, 9)).unwrap();
        assert_eq!(c.len(), 54);
    }

    /// Seeded uniform noise and a flat grey image: "not visible", never a wrong size or a panic.
    #[test]
    fn noise_is_not_a_board() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for _ in 0..3 {
            let data: Vec<u8> = (0..640 * 480).map(|_| rng.gen()).collect();
            let img = GrayImage { width: 640, height: 480, data };
            let e = detect_corners(&img, (9, 6)).unwrap_err();
            assert!(matches!(e, BoardError::NotVisible { .. }), "{e}");
            assert!(e.to_string().starts_with("no checkerboard visible"), "{e}");
        }
        let flat = GrayImage::filled(320, 240, 128);
        assert!(matches!(detect_corners(&flat, (9, 6)), Err(BoardError::NotVisible { candidates: 0 })));
        assert!(matches!(detect_corners(&flat, (2, 6)), Err(BoardError::Invalid(_))));
        assert!(matches!(detect_corners(&GrayImage::filled(8, 8, 0), (9, 6)), Err(BoardError::Invalid(_))));
        let broken = GrayImage { width: 100, height: 100, data: vec![0; 10] };
        assert!(matches!(detect_corners(&broken, (9, 6)), Err(BoardError::Invalid(_))));
    }

    /// Garbage bytes fail in the decoder with an image error, before the detector.
    #[test]
    fn garbage_bytes_are_an_image_error() {
        let e = GrayImage::decode(b"\x00\x01garbage, not a picture").unwrap_err();
        assert!(e.to_string().starts_with("not an image (first bytes 00 01"), "{e}");
    }

    /// Render a `cols x rows` inner-corner board (squares of `s` m, white margin) seen by a pinhole
    /// camera (f = 600 px, 640x480, no distortion), 4x4 supersampled per pixel (box filter); returns the
    /// image and the true corner pixels in the labelling order.
    fn render(cols: usize, rows: usize, pose: &Isometry3<f64>) -> (GrayImage, Vec<Point2<f64>>) {
        const SS: usize = 4;
        let (f, cx, cy, s) = (600.0, 319.5, 239.5, 0.025);
        let inv = pose.inverse();
        let origin = inv * Point3::origin();
        let (w, h) = (640usize, 480usize);
        let mut data = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0f64;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let u = x as f64 - 0.5 + (sx as f64 + 0.5) / SS as f64;
                        let v = y as f64 - 0.5 + (sy as f64 + 0.5) / SS as f64;
                        let dir = inv.rotation * Vector3::new((u - cx) / f, (v - cy) / f, 1.0);
                        let k = -origin.z / dir.z;
                        let (bx, by) = (origin.x + k * dir.x, origin.y + k * dir.y);
                        let (a, b) = ((bx / s).floor() + 1.0, (by / s).floor() + 1.0);
                        let (na, nb) = ((cols + 1) as f64, (rows + 1) as f64);
                        acc += if k <= 0.0 {
                            100.0
                        } else if a >= 0.0 && b >= 0.0 && a < na && b < nb {
                            if (a + b) as i64 % 2 == 0 {
                                30.0
                            } else {
                                220.0
                            }
                        } else if a >= -1.0 && b >= -1.0 && a < na + 1.0 && b < nb + 1.0 {
                            220.0 // white margin
                        } else {
                            100.0 // background
                        };
                    }
                }
                data[y * w + x] = (acc / (SS * SS) as f64).round() as u8;
            }
        }
        let truth = (0..rows)
            .flat_map(|r| (0..cols).map(move |c| (c, r)))
            .map(|(c, r)| {
                let p = pose * Point3::new(c as f64 * s, r as f64 * s, 0.0);
                Point2::new(f * p.x / p.z + cx, f * p.y / p.z + cy)
            })
            .collect();
        (GrayImage { width: w, height: h, data }, truth)
    }

    /// Rendered boards in seeded poses: every corner is found in the truth's labelling and close to
    /// the truth. On the sharp rendering (edges one pixel wide, 4x4 box-filtered, 8-bit) the
    /// gradient-orthogonality refinement has a few hundredths of a pixel of error: OpenCV's
    /// cornerSubPix gives the identical 0.100 px max / 0.047 px mean on view 0, so the bounds are
    /// 0.15 px max and 0.06 px mean. With a lens-like blur (Gaussian, sigma 1 px) it is ~0.058 px max and
    /// ~0.03 px mean over these views (bounds 0.1 and 0.04). A 9x6 board searched as 10x6 is a wrong size naming 9x6.
    #[test]
    fn rendered_board_truth() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(17);
        for view in 0..4 {
            let w = Vector3::new(rng.gen_range(-0.4..0.4), rng.gen_range(-0.4..0.4), rng.gen_range(-0.3..0.3));
            let rot = UnitQuaternion::from_scaled_axis(w);
            let centre = Vector3::new(4.0 * 0.025, 2.5 * 0.025, 0.0);
            let t = Vector3::new(rng.gen_range(-0.03..0.03), rng.gen_range(-0.02..0.02), rng.gen_range(0.45..0.6))
                - rot * centre;
            let pose = Isometry3::from_parts(Translation3::from(t), rot);
            let (img, truth) = render(9, 6, &pose);
            let blurred = Plane::from_gray(&img).blur(1.0);
            let soft = GrayImage {
                width: img.width,
                height: img.height,
                data: blurred.d.iter().map(|v| v.round().clamp(0.0, 255.0) as u8).collect(),
            };
            for (image, max_tol, mean_tol) in [(&img, 0.15, 0.06), (&soft, 0.1, 0.04)] {
                let c = detect_corners(image, (9, 6)).unwrap_or_else(|e| panic!("view {view}: {e}"));
                let errs: Vec<f64> = c.iter().zip(&truth).map(|(a, b)| (a - b).norm()).collect();
                let max = errs.iter().copied().fold(0.0, f64::max);
                let mean = errs.iter().sum::<f64>() / errs.len() as f64;
                eprintln!("view {view}: max {max:.4} px mean {mean:.4} px");
                assert!(max < max_tol && mean < mean_tol, "view {view}: max {max} mean {mean}");
            }
            if view == 0 {
                let e = detect_corners(&img, (10, 6)).unwrap_err();
                assert_eq!(e, BoardError::WrongSize { found: (9, 6), expected: (10, 6) });
            }
        }
    }

    /// Sub-pixel refinement alone converges to an ideal corner from 2 px away.
    #[test]
    fn refine_corner_converges() {
        let (img, truth) = render(9, 6, &Isometry3::translation(-0.1, -0.06, 0.5));
        for p in truth.iter().take(10) {
            let start = Point2::new(p.x + 1.5, p.y - 1.2);
            let r = refine_corner(&img, &start, SUBPIX_HALF_WINDOW, SUBPIX_MAX_ITER, SUBPIX_EPS_PX);
            assert!((r - p).norm() < 0.05, "{r} vs {p}");
        }
    }
}
