//! Motion warping (Witkin and Popovic, "Motion warping", SIGGRAPH 1995): a captured motion bent to
//! meet key frames and re-timed through time constraints, keeping its detail.
//!
//! # Time warp
//!
//! Time constraints `t_j -> t'_j` say that input frame `t_j` is shown at output frame `t'_j`. The warp
//! is a map `w` from output time to input time through the points `(t'_j, t_j)`, so the output is
//! `theta(w(t'))`. It is a **monotone piecewise-cubic Hermite** curve (Fritsch and Carlson): the
//! slope at an inner constraint is the mean of its two secants, and every slope is limited to 3 times
//! the secants on either side, which keeps each piece increasing and bounds the warp's slope by 3
//! times the steepest secant. Outside the constraints the warp has **slope 1** (identity speed): the
//! parts of the clip before the first and after the last constraint play at their own speed, and the
//! end slopes of the cubic are 1 as well (unless the limiter lowers them, when a part is slowed by more
//! than 3x: [`TimeWarp::is_c1`] says so). Unless a constraint names input frame 0 or output frame 0, the
//! clip's start is pinned (`0 -> 0`), so `--time 100=150` slows the first 100 frames to 150 and plays
//! the rest as it was. Output frames before the clip's first frame hold that frame's pose; the output
//! ends where the warp reaches the clip's last frame.
//!
//! The motion is resampled on the output time line at `s = w(i)` between input frames `a = floor(s)`
//! and `a + 1`: a joint with three rotation channels about distinct axes by **slerp** of its two
//! quaternions, written back as the Euler angles nearest the nearer input frame's; position channels
//! and other rotation channels (unwrapped) by **linear** interpolation. Linear, not cubic: it never
//! overshoots (a planted foot stays on the floor, a value stays within its neighbours), and a frame
//! whose warped time is a whole input frame is copied exactly (so the time constraints hold exactly),
//! and the frame-to-frame change is at most the input's largest times the warp's largest step.
//!
//! # Value warp
//!
//! Key constraints `(channel, output frame, value)` are met by `theta'(t) = a(t) theta(t) + b(t)` per
//! channel, `theta` the time-warped channel. At an **offset** key (the default) `a = 1` and
//! `b = value - theta`; at a **scale** key `b = 0` and `a = value / theta`. Between a channel's keys `a`
//! and `b` are interpolated by a C2 cubic spline through the keys, with zero slope at its ends; outside
//! them either the first/last key's `(a, b)` is held ([`Outside::Hold`]) or the spline eases back to
//! `a = 1, b = 0` over a fade of some frames ([`Outside::Fade`], the identity knots joining with zero
//! slope, so the change is local). The spline passes through its knots exactly, so each key is met to
//! rounding (well under 1e-9). **Key frames are frames of the output time line** (after the time warp),
//! so a key means what the user sees at that frame.

use nalgebra::{Quaternion, UnitQuaternion};

use super::rotation::{joint_channels, local_rotation, nearest_turn, set_local_rotation};
use crate::formats::bvh::{Bvh, Channel};

/// Input frame `from` is shown at output frame `to`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TimeConstraint {
    /// Input frame (0-based; may be fractional).
    pub from: f64,
    /// Output frame (0-based; may be fractional).
    pub to: f64,
}

/// How a key constraint is met.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KeyKind {
    /// `b(t_j) = value - theta(t_j)`, `a = 1` (the default).
    #[default]
    Offset,
    /// `a(t_j) = value / theta(t_j)`, `b = 0` (the channel's value must not be 0 there).
    Scale,
}

/// A key constraint: channel `channel` of joint `joint` has `value` at output frame `frame`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct KeyConstraint {
    /// Joint index in [`Bvh::joints`].
    pub joint: usize,
    /// One of the joint's channels.
    #[serde(serialize_with = "channel_name")]
    pub channel: Channel,
    /// Output frame (0-based).
    pub frame: usize,
    /// The value the channel must have there (degrees or the file's length unit).
    pub value: f64,
    /// Offset or scale.
    pub kind: KeyKind,
}

fn channel_name<S: serde::Serializer>(c: &Channel, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(c.name())
}

/// What the value warp does outside a channel's first and last key.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Outside {
    /// The first/last key's `a` and `b` are kept to the clip's ends.
    Hold,
    /// `a` and `b` ease back to 1 and 0 over this many frames before the first and after the last key.
    Fade {
        /// Frames (at least 1).
        frames: f64,
    },
}

/// Options of [`warp`].
#[derive(Debug, Clone, PartialEq)]
pub struct WarpOptions {
    /// Time constraints.
    pub times: Vec<TimeConstraint>,
    /// Key constraints (frames of the output time line).
    pub keys: Vec<KeyConstraint>,
    /// The value warp outside the keys.
    pub outside: Outside,
}

/// What is wrong with a warp request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WarpError {
    /// A clip without frames.
    #[error("the clip has no frames: nothing to warp")]
    Empty,
    /// A frame row of the wrong length or a non-finite value.
    #[error("frame {frame}: {what}")]
    BadFrame {
        /// 0-based frame.
        frame: usize,
        /// What is wrong.
        what: String,
    },
    /// A time constraint outside the clip or not finite.
    #[error("time constraint {from}={to}: {why}")]
    BadTime {
        /// Input frame.
        from: f64,
        /// Output frame.
        to: f64,
        /// Why.
        why: String,
    },
    /// Time constraints that would run time backwards or stand still.
    #[error(
        "time constraints {a_from}={a_to} and {b_from}={b_to} are not increasing together: a time warp must be \
         monotone (later input frames at later output frames)"
    )]
    NotMonotone {
        /// Earlier constraint's input frame.
        a_from: f64,
        /// Its output frame.
        a_to: f64,
        /// Later constraint's input frame.
        b_from: f64,
        /// Its output frame.
        b_to: f64,
    },
    /// A key on a joint that does not exist.
    #[error("key on joint {joint}: the hierarchy has {joints} joints")]
    NoSuchJoint {
        /// The index.
        joint: usize,
        /// Joints in the hierarchy.
        joints: usize,
    },
    /// A key on a channel the joint does not have.
    #[error("joint `{joint}` has no {channel} channel (it has {has})")]
    NoSuchChannel {
        /// Joint name.
        joint: String,
        /// The channel asked for.
        channel: &'static str,
        /// The channels it has.
        has: String,
    },
    /// A key past the output's end.
    #[error("key at output frame {frame}: the warped clip has frames 0..={last}")]
    KeyFrameOutOfRange {
        /// The key's frame.
        frame: usize,
        /// Last output frame.
        last: usize,
    },
    /// Two keys on one channel at one frame.
    #[error("two keys on {joint}.{channel} at frame {frame}")]
    DuplicateKey {
        /// Joint name.
        joint: String,
        /// Channel name.
        channel: &'static str,
        /// Frame.
        frame: usize,
    },
    /// A non-finite key value.
    #[error("key on {joint}.{channel} at frame {frame}: value {value} is not finite")]
    BadValue {
        /// Joint name.
        joint: String,
        /// Channel name.
        channel: &'static str,
        /// Frame.
        frame: usize,
        /// The value.
        value: f64,
    },
    /// A scale key where the channel is 0.
    #[error(
        "scale key on {joint}.{channel} at frame {frame}: the channel is {current} there, which no scale turns \
         into {value}; use an offset key"
    )]
    ScaleOfZero {
        /// Joint name.
        joint: String,
        /// Channel name.
        channel: &'static str,
        /// Frame.
        frame: usize,
        /// The channel's value there.
        current: f64,
        /// The key's value.
        value: f64,
    },
    /// A fade shorter than a frame or not finite.
    #[error("fade of {0} frames: give at least 1 frame (or hold the keys' change)")]
    BadFade(f64),
}

/// The time warp: output time -> input time (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct TimeWarp {
    /// Knots on the output time line, strictly increasing.
    out_knots: Vec<f64>,
    /// Knots on the input time line, strictly increasing.
    in_knots: Vec<f64>,
    /// Slope at each knot.
    slopes: Vec<f64>,
    /// Input frames.
    input_frames: usize,
    /// Whether `0 -> 0` was added.
    anchored: bool,
}

/// Cubic Hermite on `[x0, x0 + h]`: values `y0, y1`, slopes `d0, d1`, at `t`. Exactly `y0` at `t == x0`.
fn hermite(x0: f64, h: f64, y0: f64, y1: f64, d0: f64, d1: f64, t: f64) -> f64 {
    let s = (t - x0) / h;
    let s2 = s * s;
    let s3 = s2 * s;
    (2.0 * s3 - 3.0 * s2 + 1.0) * y0 + (s3 - 2.0 * s2 + s) * h * d0 + (-2.0 * s3 + 3.0 * s2) * y1 + (s3 - s2) * h * d1
}

/// Index `i` of the knot interval `[x_i, x_{i+1})` holding `t` (`x` strictly increasing, `x_0 <= t <
/// x_last`).
fn interval(x: &[f64], t: f64) -> usize {
    let i = x.partition_point(|&k| k <= t);
    i.saturating_sub(1).min(x.len().saturating_sub(2))
}

impl TimeWarp {
    /// The warp through `constraints` for a clip of `input_frames` frames.
    ///
    /// # Errors
    ///
    /// A constraint that is not finite, whose input frame is outside the clip, whose output frame is
    /// negative, two constraints on one input or output frame, or constraints whose input and output
    /// frames do not increase together.
    pub fn new(constraints: &[TimeConstraint], input_frames: usize) -> Result<Self, WarpError> {
        if input_frames == 0 {
            return Err(WarpError::Empty);
        }
        let last = (input_frames - 1) as f64;
        for c in constraints {
            let bad = |why: String| WarpError::BadTime { from: c.from, to: c.to, why };
            if !c.from.is_finite() || !c.to.is_finite() {
                return Err(bad("frames must be finite numbers".into()));
            }
            if c.from < 0.0 || c.from > last {
                return Err(bad(format!("input frame {} is outside the clip (frames 0..={last})", c.from)));
            }
            if c.to < 0.0 {
                return Err(bad("the output frame must not be negative".into()));
            }
        }
        let mut pts: Vec<(f64, f64)> = constraints.iter().map(|c| (c.to, c.from)).collect();
        let anchored = !pts.iter().any(|&(to, from)| to == 0.0 || from == 0.0);
        if anchored {
            pts.push((0.0, 0.0));
        }
        pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
        for p in pts.windows(2) {
            if let [(a_to, a_from), (b_to, b_from)] = *p {
                if !(b_to > a_to && b_from > a_from) {
                    return Err(WarpError::NotMonotone { a_from, a_to, b_from, b_to });
                }
            }
        }
        let out_knots: Vec<f64> = pts.iter().map(|p| p.0).collect();
        let in_knots: Vec<f64> = pts.iter().map(|p| p.1).collect();
        let m = pts.len();
        let secants: Vec<f64> = (0..m.saturating_sub(1))
            .map(|i| (in_knots[i + 1] - in_knots[i]) / (out_knots[i + 1] - out_knots[i]))
            .collect();
        let mut slopes = vec![1.0; m];
        for i in 1..m.saturating_sub(1) {
            slopes[i] = 0.5 * (secants[i - 1] + secants[i]);
        }
        // Fritsch-Carlson: with alpha = m_i / delta, beta = m_{i+1} / delta (all positive here), a
        // piece with alpha^2 + beta^2 <= 9 is strictly increasing (that circle lies inside their
        // monotonicity region and touches its edge only on the axes); slopes above it are scaled
        // back onto it. Lowering a slope keeps the previous piece inside its circle.
        for (i, d) in secants.iter().enumerate() {
            let (alpha, beta) = (slopes[i] / d, slopes[i + 1] / d);
            let r2 = alpha * alpha + beta * beta;
            if r2 > 9.0 {
                let tau = 3.0 / r2.sqrt();
                slopes[i] = tau * alpha * d;
                slopes[i + 1] = tau * beta * d;
            }
        }
        Ok(TimeWarp { out_knots, in_knots, slopes, input_frames, anchored })
    }

    /// Whether the `0 -> 0` anchor was added (no constraint named input or output frame 0).
    pub fn anchored(&self) -> bool {
        self.anchored
    }

    /// Whether the warp's slope is continuous where it joins the identity-speed parts (false when the
    /// limiter lowered an end slope below 1).
    pub fn is_c1(&self) -> bool {
        // The end slopes start at exactly 1 and are only ever scaled down: 1e-12 tells them apart.
        let one = |s: &f64| (s - 1.0).abs() < 1e-12;
        self.slopes.first().is_none_or(one) && self.slopes.last().is_none_or(one)
    }

    /// The input time shown at output time `t` (not clamped to the clip).
    pub fn input_time(&self, t: f64) -> f64 {
        let (x, y, d) = (&self.out_knots, &self.in_knots, &self.slopes);
        match (x.first(), x.last(), y.first(), y.last()) {
            (Some(&x0), Some(&xl), Some(&y0), Some(&yl)) => {
                if t < x0 {
                    y0 + (t - x0)
                } else if t >= xl {
                    yl + (t - xl)
                } else {
                    let i = interval(x, t);
                    hermite(x[i], x[i + 1] - x[i], y[i], y[i + 1], d[i], d[i + 1], t)
                }
            }
            _ => t,
        }
    }

    /// Frames of the output: up to the one where the warp reaches the clip's last frame.
    pub fn output_frames(&self) -> usize {
        let last_in = (self.input_frames - 1) as f64;
        let end = match (self.out_knots.last(), self.in_knots.last()) {
            (Some(&xl), Some(&yl)) => xl + (last_in - yl),
            _ => last_in,
        };
        // 1e-9: a whole frame computed as 99.99999999999 is that frame.
        (end + 1e-9).floor().max(0.0) as usize + 1
    }

    /// The knots `(output frame, input frame)`, the anchor included.
    pub fn knots(&self) -> Vec<(f64, f64)> {
        self.out_knots.iter().copied().zip(self.in_knots.iter().copied()).collect()
    }
}

/// The slerp of two unit quaternions along the shorter arc (no panic at any angle).
fn slerp(q0: &UnitQuaternion<f64>, q1: &UnitQuaternion<f64>, f: f64) -> UnitQuaternion<f64> {
    let a = q0.coords;
    let mut b = q1.coords;
    let mut dot = a.dot(&b);
    if dot < 0.0 {
        b = -b;
        dot = -dot;
    }
    let dot = dot.min(1.0);
    let c = if dot > 0.9999 {
        a * (1.0 - f) + b * f
    } else {
        let theta = dot.acos();
        let s = theta.sin();
        a * (((1.0 - f) * theta).sin() / s) + b * ((f * theta).sin() / s)
    };
    UnitQuaternion::new_normalize(Quaternion::from(c))
}

/// The motion resampled on the warp's output time line (see the module docs).
pub fn resample(bvh: &Bvh, warp: &TimeWarp) -> Bvh {
    resample_with_progress(bvh, warp, &mut |_, _| {})
}

/// [`resample`], calling `progress(done, total)` every 4096 output frames.
pub fn resample_with_progress(bvh: &Bvh, warp: &TimeWarp, progress: &mut dyn FnMut(usize, usize)) -> Bvh {
    let n = bvh.frames.len();
    let mut out = Bvh { joints: bvh.joints.clone(), frame_time_s: bvh.frame_time_s, frames: Vec::new() };
    if n == 0 {
        return out;
    }
    let last = (n - 1) as f64;
    let plans: Vec<_> = bvh.joints.iter().map(joint_channels).collect();
    let total = warp.output_frames();
    for i in 0..total {
        if i % 4096 == 0 {
            progress(i, total);
        }
        let s = warp.input_time(i as f64).clamp(0.0, last);
        let a = (s.floor() as usize).min(n - 1);
        let f = s - a as f64;
        let row_a = &bvh.frames[a];
        if f == 0.0 || a + 1 >= n {
            out.frames.push(row_a.clone());
            continue;
        }
        let row_b = &bvh.frames[a + 1];
        let mut row: Vec<f64> = if f < 0.5 { row_a.clone() } else { row_b.clone() };
        for (j, ch) in plans.iter().enumerate() {
            for &c in &ch.position_columns {
                if let (Some(x), Some(y), Some(o)) = (row_a.get(c), row_b.get(c), row.get_mut(c)) {
                    *o = x + f * (y - x);
                }
            }
            if ch.three_axes().is_some() {
                let q = slerp(&local_rotation(bvh, row_a, j), &local_rotation(bvh, row_b, j), f);
                // Three distinct axes: cannot fail; the nearer frame's angles stay if it did.
                let _ = set_local_rotation(bvh, &mut row, j, &q);
            } else {
                for &c in &ch.rotation_columns {
                    if let (Some(x), Some(y), Some(o)) = (row_a.get(c), row_b.get(c), row.get_mut(c)) {
                        *o = x + f * (nearest_turn(*y, *x) - x);
                    }
                }
            }
        }
        out.frames.push(row);
    }
    out
}

/// A C2 cubic spline through `(x_i, y_i)` (x strictly increasing) with zero slope at both ends,
/// constant outside.
#[derive(Debug, Clone)]
struct Spline {
    x: Vec<f64>,
    y: Vec<f64>,
    d: Vec<f64>,
}

impl Spline {
    fn new(x: Vec<f64>, y: Vec<f64>) -> Self {
        let m = x.len();
        let mut d = vec![0.0; m];
        if m > 2 {
            // Interior slopes from the C2 conditions (end slopes 0): tridiagonal, diagonally dominant,
            // solved by the Thomas algorithm.
            let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
            let delta: Vec<f64> = (0..m - 1).map(|i| (y[i + 1] - y[i]) / h[i]).collect();
            let k = m - 2;
            let mut diag = vec![0.0; k];
            let mut upper = vec![0.0; k];
            let mut lower = vec![0.0; k];
            let mut rhs = vec![0.0; k];
            for r in 0..k {
                let i = r + 1;
                lower[r] = h[i];
                diag[r] = 2.0 * (h[i - 1] + h[i]);
                upper[r] = h[i - 1];
                rhs[r] = 3.0 * (h[i] * delta[i - 1] + h[i - 1] * delta[i]);
            }
            for r in 1..k {
                let w = lower[r] / diag[r - 1];
                diag[r] -= w * upper[r - 1];
                rhs[r] -= w * rhs[r - 1];
            }
            let mut sol = vec![0.0; k];
            for r in (0..k).rev() {
                let next = if r + 1 < k { upper[r] * sol[r + 1] } else { 0.0 };
                sol[r] = (rhs[r] - next) / diag[r];
            }
            d[1..m - 1].copy_from_slice(&sol);
        }
        Spline { x, y, d }
    }

    fn eval(&self, t: f64) -> f64 {
        let (x, y, d) = (&self.x, &self.y, &self.d);
        match (x.first(), x.last(), y.first(), y.last()) {
            (Some(&x0), Some(&xl), Some(&y0), Some(&yl)) => {
                if t <= x0 {
                    y0
                } else if t >= xl {
                    yl
                } else {
                    let i = interval(x, t);
                    hermite(x[i], x[i + 1] - x[i], y[i], y[i + 1], d[i], d[i + 1], t)
                }
            }
            _ => 0.0,
        }
    }
}

/// How one constraint came out.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct KeyResult {
    /// The constraint.
    pub key: KeyConstraint,
    /// Joint name.
    pub joint_name: String,
    /// The time-warped channel's value there before the value warp.
    pub before: f64,
    /// `|output - value|`.
    pub residual: f64,
}

/// How a time constraint came out.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TimeResult {
    /// The constraint.
    pub constraint: TimeConstraint,
    /// `|w(to) - from|`.
    pub residual: f64,
}

/// What [`warp`] did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WarpReport {
    /// Input frames.
    pub input_frames: usize,
    /// Output frames.
    pub output_frames: usize,
    /// Whether the `0 -> 0` anchor was added.
    pub anchored: bool,
    /// Whether the warp's slope is continuous at the ends of the constrained span.
    pub time_warp_c1: bool,
    /// Smallest input-frame advance from one output frame to the next.
    pub min_step: f64,
    /// Largest input-frame advance from one output frame to the next.
    pub max_step: f64,
    /// Time constraints and residuals.
    pub times: Vec<TimeResult>,
    /// Key constraints and residuals.
    pub keys: Vec<KeyResult>,
    /// The largest residual of all constraints.
    pub max_residual: f64,
}

/// The channel column of a key, checked.
fn key_column(bvh: &Bvh, key: &KeyConstraint) -> Result<usize, WarpError> {
    let joint =
        bvh.joints.get(key.joint).ok_or(WarpError::NoSuchJoint { joint: key.joint, joints: bvh.joints.len() })?;
    let k = joint.channels.iter().position(|c| *c == key.channel).ok_or_else(|| WarpError::NoSuchChannel {
        joint: joint.name.clone(),
        channel: key.channel.name(),
        has: if joint.channels.is_empty() {
            "no channels".into()
        } else {
            joint.channels.iter().map(|c| c.name()).collect::<Vec<_>>().join(" ")
        },
    })?;
    Ok(joint.channel_offset + k)
}

/// Warp `bvh`: time warp, resampling, then the value warp of every keyed channel (see the module
/// docs). Returns the motion and the constraints' residuals.
///
/// # Errors
///
/// See [`WarpError`]: an empty clip or bad rows, bad or non-monotone time constraints, keys on
/// missing joints or channels, past the output's end, duplicated, non-finite, or scaling a zero.
pub fn warp(bvh: &Bvh, options: &WarpOptions) -> Result<(Bvh, WarpReport), WarpError> {
    warp_with_progress(bvh, options, &mut |_, _| {})
}

/// [`warp`], calling `progress(done, total)` during the resampling (output frames).
///
/// # Errors
///
/// As [`warp`].
pub fn warp_with_progress(
    bvh: &Bvh,
    options: &WarpOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Bvh, WarpReport), WarpError> {
    let n = bvh.frames.len();
    if n == 0 {
        return Err(WarpError::Empty);
    }
    if let Some((frame, what)) = super::bad_frame(bvh) {
        return Err(WarpError::BadFrame { frame, what });
    }
    if let Outside::Fade { frames } = options.outside {
        if !(frames.is_finite() && frames >= 1.0) {
            return Err(WarpError::BadFade(frames));
        }
    }
    let tw = TimeWarp::new(&options.times, n)?;
    let mut out = resample_with_progress(bvh, &tw, progress);
    let m = out.frames.len();
    // Keys: checked, grouped by column.
    let mut columns: Vec<(usize, Vec<KeyConstraint>)> = Vec::new();
    for key in &options.keys {
        let column = key_column(bvh, key)?;
        let name = bvh.joints.get(key.joint).map(|j| j.name.clone()).unwrap_or_default();
        if key.frame >= m {
            return Err(WarpError::KeyFrameOutOfRange { frame: key.frame, last: m - 1 });
        }
        if !key.value.is_finite() {
            return Err(WarpError::BadValue {
                joint: name,
                channel: key.channel.name(),
                frame: key.frame,
                value: key.value,
            });
        }
        match columns.iter_mut().find(|(c, _)| *c == column) {
            Some((_, keys)) => {
                if keys.iter().any(|k| k.frame == key.frame) {
                    return Err(WarpError::DuplicateKey { joint: name, channel: key.channel.name(), frame: key.frame });
                }
                keys.push(*key);
            }
            None => columns.push((column, vec![*key])),
        }
    }
    let mut key_results = Vec::new();
    for (column, keys) in &mut columns {
        keys.sort_by_key(|k| k.frame);
        let theta: Vec<f64> = out.frames.iter().map(|r| r.get(*column).copied().unwrap_or(0.0)).collect();
        let (mut xs, mut a_knots, mut b_knots) = (Vec::new(), Vec::new(), Vec::new());
        for key in keys.iter() {
            let current = theta.get(key.frame).copied().unwrap_or(0.0);
            let (a, b) = match key.kind {
                KeyKind::Offset => (1.0, key.value - current),
                KeyKind::Scale => {
                    // 1e-9: below the 6 decimals a file keeps; a scale there would be ~1e9 or more.
                    if current.abs() < 1e-9 {
                        let joint = bvh.joints.get(key.joint).map(|j| j.name.clone()).unwrap_or_default();
                        return Err(WarpError::ScaleOfZero {
                            joint,
                            channel: key.channel.name(),
                            frame: key.frame,
                            current,
                            value: key.value,
                        });
                    }
                    (key.value / current, 0.0)
                }
            };
            xs.push(key.frame as f64);
            a_knots.push(a);
            b_knots.push(b);
        }
        if let Outside::Fade { frames } = options.outside {
            if let (Some(&first), Some(&last)) = (xs.first(), xs.last()) {
                xs.insert(0, first - frames);
                a_knots.insert(0, 1.0);
                b_knots.insert(0, 0.0);
                xs.push(last + frames);
                a_knots.push(1.0);
                b_knots.push(0.0);
            }
        }
        let sa = Spline::new(xs.clone(), a_knots);
        let sb = Spline::new(xs, b_knots);
        for (i, row) in out.frames.iter_mut().enumerate() {
            let t = i as f64;
            if let (Some(v), Some(th)) = (row.get_mut(*column), theta.get(i)) {
                *v = sa.eval(t) * th + sb.eval(t);
            }
        }
        for key in keys.iter() {
            let got = out.frames.get(key.frame).and_then(|r| r.get(*column)).copied().unwrap_or(f64::NAN);
            key_results.push(KeyResult {
                key: *key,
                joint_name: bvh.joints.get(key.joint).map(|j| j.name.clone()).unwrap_or_default(),
                before: theta.get(key.frame).copied().unwrap_or(f64::NAN),
                residual: (got - key.value).abs(),
            });
        }
    }
    let times: Vec<TimeResult> = options
        .times
        .iter()
        .map(|c| TimeResult { constraint: *c, residual: (tw.input_time(c.to) - c.from).abs() })
        .collect();
    let last = (n - 1) as f64;
    let steps: Vec<f64> = (0..m.saturating_sub(1))
        .map(|i| tw.input_time((i + 1) as f64).clamp(0.0, last) - tw.input_time(i as f64).clamp(0.0, last))
        .collect();
    let max_residual =
        times.iter().map(|t| t.residual).chain(key_results.iter().map(|k| k.residual)).fold(0.0, f64::max);
    let report = WarpReport {
        input_frames: n,
        output_frames: m,
        anchored: tw.anchored(),
        time_warp_c1: tw.is_c1(),
        min_step: if steps.is_empty() { 0.0 } else { steps.iter().copied().fold(f64::INFINITY, f64::min) },
        max_step: steps.iter().copied().fold(0.0, f64::max),
        times,
        keys: key_results,
        max_residual,
    };
    Ok((out, report))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    use crate::formats::reference_bvh as reference;

    fn all_references() -> Vec<(String, Bvh)> {
        let Some(dir) = crate::formats::require_reference_data() else { return Vec::new() };
        let mut names: Vec<String> = std::fs::read_dir(dir.join("bvh"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".bvh"))
            .collect();
        names.sort();
        names.into_iter().map(|n| (n.clone(), reference(&n).unwrap())).collect()
    }

    fn tc(from: f64, to: f64) -> TimeConstraint {
        TimeConstraint { from, to }
    }

    fn key(bvh: &Bvh, joint: &str, channel: Channel, frame: usize, value: f64, kind: KeyKind) -> KeyConstraint {
        KeyConstraint { joint: bvh.joint_index(joint).unwrap(), channel, frame, value, kind }
    }

    #[test]
    fn no_constraints_is_the_identity() {
        for (name, bvh) in all_references() {
            for outside in [Outside::Hold, Outside::Fade { frames: 10.0 }] {
                let (out, report) = warp(&bvh, &WarpOptions { times: vec![], keys: vec![], outside }).unwrap();
                assert_eq!(out, bvh, "{name}");
                assert_eq!(report.output_frames, bvh.frames.len());
                assert!(report.anchored && report.time_warp_c1);
            }
        }
    }

    #[test]
    fn time_warp_is_monotone_through_random_constraints() {
        // Seeded random constraint sets, speed ratios from 1/20 to 20 between constraints. The warp
        // meets every constraint bit for bit, increases strictly on a 0.01-frame grid, and its slope
        // stays within (0, 3 * the steepest secant or 1] (Fritsch-Carlson's limit), checked with 1e-9
        // slack for the finite difference's rounding.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2026);
        for trial in 0..300 {
            let n = rng.gen_range(20..2000usize);
            let k = rng.gen_range(1..8usize);
            let mut from: Vec<usize> = (0..k).map(|_| rng.gen_range(0..n)).collect();
            from.sort_unstable();
            from.dedup();
            let mut to = Vec::new();
            let mut t = rng.gen_range(0.0..30.0f64).round();
            for (i, f) in from.iter().enumerate() {
                if i > 0 {
                    let gap = (f - from[i - 1]) as f64 * 20f64.powf(rng.gen_range(-1.0..1.0));
                    t += gap.max(1.0).round();
                }
                to.push(t);
            }
            let cs: Vec<TimeConstraint> = from.iter().zip(&to).map(|(&f, &t)| tc(f as f64, t)).collect();
            let w = TimeWarp::new(&cs, n).unwrap();
            for c in &cs {
                assert_eq!(w.input_time(c.to).to_bits(), c.from.to_bits(), "trial {trial}: {c:?}");
            }
            let knots = w.knots();
            let steepest = knots.windows(2).map(|p| (p[1].1 - p[0].1) / (p[1].0 - p[0].0)).fold(1.0f64, f64::max);
            let end = w.output_frames() as f64 + 5.0;
            let h = 0.01;
            let mut prev = w.input_time(-5.0);
            let mut t = -5.0 + h;
            while t <= end {
                let v = w.input_time(t);
                assert!(v > prev, "trial {trial}: not increasing at {t}: {prev} -> {v}");
                assert!((v - prev) / h <= 3.0 * steepest * (1.0 + 1e-9) + 1e-9, "trial {trial}: slope at {t}");
                prev = v;
                t += h;
            }
            let last = w.output_frames() - 1;
            assert!(w.input_time(last as f64) <= (n - 1) as f64 + 1e-9);
            assert!(w.input_time((last + 1) as f64) > (n - 1) as f64 - 1e-9);
        }
    }

    #[test]
    fn every_constraint_is_met_on_reference_clips() {
        // CMU 131_01 (994 frames, 120 Hz) and the Bandai walk (195 frames): time constraints that slow
        // one part and speed up another, offset and scale keys on position and rotation channels.
        // Keys: |output - value| <= 1e-9 (the spline passes through its knots exactly; a * theta + b
        // rounds at 1e-16 relative). Time constraints: output frame t'_j is input frame t_j, exactly,
        // on every channel without a key.
        type Keys = Vec<(&'static str, Channel, usize, f64, KeyKind)>;
        let cases: Vec<(&str, Vec<TimeConstraint>, Keys)> = vec![
            (
                "cmu_131_01.bvh",
                vec![tc(200.0, 300.0), tc(500.0, 520.0), tc(800.0, 760.0)],
                vec![
                    ("Hips", Channel::Yposition, 100, 15.0, KeyKind::Offset),
                    ("Hips", Channel::Yposition, 400, 17.5, KeyKind::Offset),
                    ("LeftHip", Channel::Xrotation, 350, -40.0, KeyKind::Scale),
                    ("LeftHip", Channel::Xrotation, 600, 10.0, KeyKind::Offset),
                    ("RightShoulder", Channel::Zrotation, 900, 45.0, KeyKind::Offset),
                ],
            ),
            (
                "bandai1_walk_normal_001.bvh",
                vec![tc(0.0, 10.0), tc(100.0, 150.0)],
                vec![
                    ("Hips", Channel::Yposition, 50, 80.0, KeyKind::Offset),
                    ("Spine", Channel::Xrotation, 120, 20.0, KeyKind::Scale),
                ],
            ),
        ];
        for (name, times, keys) in cases {
            let Some(bvh) = reference(name) else { return };
            let keys: Vec<KeyConstraint> = keys.iter().map(|&(j, c, f, v, k)| key(&bvh, j, c, f, v, k)).collect();
            for outside in [Outside::Hold, Outside::Fade { frames: 40.0 }] {
                let opts = WarpOptions { times: times.clone(), keys: keys.clone(), outside };
                let (out, report) = warp(&bvh, &opts).unwrap();
                println!(
                    "{name} {outside:?}: {} -> {} frames, steps {:.3}..{:.3}, max residual {:e}",
                    report.input_frames, report.output_frames, report.min_step, report.max_step, report.max_residual
                );
                assert!(report.max_residual <= 1e-9);
                for k in &keys {
                    let col = key_column(&bvh, k).unwrap();
                    assert!((out.frames[k.frame][col] - k.value).abs() <= 1e-9);
                }
                let keyed: Vec<usize> = keys.iter().map(|k| key_column(&bvh, k).unwrap()).collect();
                for c in &times {
                    let (o, i) = (c.to as usize, c.from as usize);
                    for col in (0..bvh.channel_count()).filter(|c| !keyed.contains(c)) {
                        assert_eq!(
                            out.frames[o][col].to_bits(),
                            bvh.frames[i][col].to_bits(),
                            "{name} {c:?} col {col}"
                        );
                    }
                }
                assert_eq!(out.frames.len(), report.output_frames);
            }
        }
    }

    /// Largest frame-to-frame change of each channel.
    fn max_steps(b: &Bvh) -> Vec<f64> {
        (0..b.channel_count())
            .map(|c| b.frames.windows(2).map(|w| (w[1][c] - w[0][c]).abs()).fold(0.0, f64::max))
            .collect()
    }

    /// Largest frame-to-frame rotation angle (degrees) of each joint with three rotation axes.
    fn max_angular_steps(b: &Bvh) -> Vec<Option<f64>> {
        b.joints
            .iter()
            .enumerate()
            .map(|(j, joint)| {
                joint_channels(joint).three_axes().map(|_| {
                    b.frames
                        .windows(2)
                        .map(|w| local_rotation(b, &w[0], j).angle_to(&local_rotation(b, &w[1], j)).to_degrees())
                        .fold(0.0, f64::max)
                })
            })
            .collect()
    }

    #[test]
    fn time_warp_makes_no_velocity_spikes() {
        // Resampling is linear in positions and slerp in rotations, both Lipschitz: over an output
        // step the value moves at most (input frames advanced) x (largest change per input frame).
        // So per channel max |out[i+1] - out[i]| <= max_step * (input's largest step) for positions
        // and single-axis angles, and per joint the rotation angle between output frames <=
        // max_step * the input's largest angle step. 1e-9 relative slack: rounding.
        for (name, bvh) in all_references().into_iter().filter(|(_, b)| b.frames.len() > 10) {
            let n = bvh.frames.len() as f64;
            let times = vec![tc((n * 0.3).round(), (n * 0.6).round()), tc((n * 0.7).round(), (n * 0.8).round())];
            let (out, report) = warp(&bvh, &WarpOptions { times, keys: vec![], outside: Outside::Hold }).unwrap();
            let vin = max_steps(&bvh);
            let vout = max_steps(&out);
            let mut worst = 0.0f64;
            for (j, joint) in bvh.joints.iter().enumerate() {
                let ch = joint_channels(joint);
                let mut cols = ch.position_columns.clone();
                if ch.three_axes().is_none() {
                    cols.extend(&ch.rotation_columns);
                }
                for c in cols {
                    let bound = report.max_step * vin[c];
                    if bound > 1e-6 {
                        worst = worst.max(vout[c] / bound);
                    }
                    assert!(
                        vout[c] <= bound * (1.0 + 1e-9) + 1e-12,
                        "{name} {} col {c}: {} > {bound}",
                        bvh.joints[j].name,
                        vout[c]
                    );
                }
            }
            let ain = max_angular_steps(&bvh);
            let aout = max_angular_steps(&out);
            for (j, (a, b)) in ain.iter().zip(&aout).enumerate() {
                if let (Some(a), Some(b)) = (a, b) {
                    let bound = report.max_step * a;
                    if bound > 1e-6 {
                        worst = worst.max(b / bound);
                    }
                    assert!(*b <= bound * (1.0 + 1e-9) + 1e-9, "{name} {}: {b} deg > {bound}", bvh.joints[j].name);
                }
            }
            println!("{name}: max step {:.3}, largest output change / bound = {worst:.4}", report.max_step);
        }
    }

    #[test]
    fn value_warp_makes_no_velocity_spikes() {
        // One offset key per channel with a fade of F frames: the displacement b(t) is a spline
        // 0 -> b_j -> 0 over knots F apart with zero slopes at the three knots (the middle one by
        // symmetry), i.e. two Hermite pieces whose largest slope is 1.5 |b_j| / F. So per channel
        // max |out[i+1] - out[i]| <= (input's largest step) * max_step + 1.5 |b_j| / F, and the
        // output equals the time-warped motion (without keys) further than F frames from the key.
        let Some(bvh) = reference("cmu_131_01.bvh") else { return };
        let fade = 30.0;
        let times = vec![tc(300.0, 450.0)];
        let keys = vec![
            key(&bvh, "Hips", Channel::Yposition, 200, 10.0, KeyKind::Offset),
            key(&bvh, "LeftHip", Channel::Xrotation, 500, 30.0, KeyKind::Offset),
            key(&bvh, "lowerback", Channel::Zrotation, 700, -25.0, KeyKind::Offset),
        ];
        let opts = WarpOptions { times: times.clone(), keys: keys.clone(), outside: Outside::Fade { frames: fade } };
        let (out, report) = warp(&bvh, &opts).unwrap();
        let (plain, _) = warp(&bvh, &WarpOptions { times, keys: vec![], outside: Outside::Hold }).unwrap();
        let vin = max_steps(&bvh);
        let vout = max_steps(&out);
        for r in &report.keys {
            let col = key_column(&bvh, &r.key).unwrap();
            let b = r.key.value - r.before;
            let bound = vin[col] * report.max_step + 1.5 * b.abs() / fade;
            println!(
                "{}.{}: offset {b:.3}, largest step {:.4} <= bound {bound:.4}",
                r.joint_name,
                r.key.channel.name(),
                vout[col]
            );
            assert!(vout[col] <= bound * (1.0 + 1e-9), "{}: {} > {bound}", r.joint_name, vout[col]);
            for (i, (o, p)) in out.frames.iter().zip(&plain.frames).enumerate() {
                if (i as f64 - r.key.frame as f64).abs() >= fade {
                    assert_eq!(o[col].to_bits(), p[col].to_bits(), "frame {i}");
                }
            }
        }
        // Channels without keys are the time-warped motion itself.
        let keyed: Vec<usize> = keys.iter().map(|k| key_column(&bvh, k).unwrap()).collect();
        for (o, p) in out.frames.iter().zip(&plain.frames) {
            for c in (0..bvh.channel_count()).filter(|c| !keyed.contains(c)) {
                assert_eq!(o[c].to_bits(), p[c].to_bits());
            }
        }
    }

    #[test]
    fn hold_keeps_the_change_and_scale_keys_scale() {
        // Hold: past the last key the offset stays (b held); a scale key multiplies the channel
        // around it (b = 0, a = value / theta).
        let Some(bvh) = reference("bandai1_walk_normal_001.bvh") else { return };
        let col = bvh.joints[bvh.joint_index("Hips").unwrap()].channel_offset + 1;
        let k = key(&bvh, "Hips", Channel::Yposition, 100, bvh.frames[100][col] + 5.0, KeyKind::Offset);
        let (out, _) = warp(&bvh, &WarpOptions { times: vec![], keys: vec![k], outside: Outside::Hold }).unwrap();
        for (o, i) in out.frames.iter().zip(&bvh.frames) {
            // One knot: b is 5 everywhere (5 + theta - theta rounds within 1e-12 of the cm values).
            assert!((o[col] - i[col] - 5.0).abs() < 1e-12);
        }
        let target = bvh.frames[60][col] * 1.1;
        let k = key(&bvh, "Hips", Channel::Yposition, 60, target, KeyKind::Scale);
        let (out, r) = warp(&bvh, &WarpOptions { times: vec![], keys: vec![k], outside: Outside::Hold }).unwrap();
        assert!(r.max_residual < 1e-9);
        for (o, i) in out.frames.iter().zip(&bvh.frames) {
            // a = 1.1 everywhere.
            assert!((o[col] - 1.1 * i[col]).abs() < 1e-9);
        }
    }

    #[test]
    fn slerp_halves_the_angle() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        for _ in 0..1000 {
            let q0 = UnitQuaternion::from_euler_angles(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(-3.0..3.0),
            );
            let q1 = UnitQuaternion::from_euler_angles(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(-3.0..3.0),
            );
            let f = rng.gen_range(0.0..1.0);
            let q = slerp(&q0, &q1, f);
            let total = q0.angle_to(&q1);
            // Along the shorter arc: the angles to both ends add up and split as f : 1 - f (1e-9 rad:
            // acos near 0 and the nlerp branch below 0.8 degrees are good to ~1e-9).
            assert!((q0.angle_to(&q) - f * total).abs() < 1e-6, "{f} {total}");
            assert!((q.angle_to(&q1) - (1.0 - f) * total).abs() < 1e-6);
        }
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let flipped = UnitQuaternion::new_unchecked(-q.into_inner());
        assert!(slerp(&q, &flipped, 0.5).angle_to(&q) < 1e-9, "q and -q are the same rotation");
    }

    #[test]
    fn bad_constraints_are_errors() {
        let Some(bvh) = reference("bandai2_wave-left-hand_active_011.bvh") else { return };
        let opts =
            |times: Vec<TimeConstraint>, keys: Vec<KeyConstraint>| WarpOptions { times, keys, outside: Outside::Hold };
        let e = warp(&bvh, &opts(vec![tc(5.0, 10.0), tc(8.0, 9.0)], vec![])).unwrap_err();
        assert!(matches!(e, WarpError::NotMonotone { .. }), "{e}");
        println!("{e}");
        assert!(matches!(
            warp(&bvh, &opts(vec![tc(5.0, 10.0), tc(5.0, 12.0)], vec![])),
            Err(WarpError::NotMonotone { .. })
        ));
        assert!(matches!(warp(&bvh, &opts(vec![tc(19.0, 10.0)], vec![])), Err(WarpError::BadTime { .. })));
        assert!(matches!(warp(&bvh, &opts(vec![tc(3.0, -1.0)], vec![])), Err(WarpError::BadTime { .. })));
        assert!(matches!(warp(&bvh, &opts(vec![tc(f64::NAN, 1.0)], vec![])), Err(WarpError::BadTime { .. })));
        let k = key(&bvh, "Hips", Channel::Xrotation, 5, 1.0, KeyKind::Offset);
        assert!(warp(&bvh, &opts(vec![], vec![k])).is_ok());
        // Bandai joints have 6 channels; a one-channel hierarchy lacks the others.
        let mut one = bvh.clone();
        one.joints.truncate(1);
        one.joints[0].channels = vec![Channel::Zrotation];
        one.frames.iter_mut().for_each(|r| r.truncate(1));
        let k1 = KeyConstraint { joint: 0, channel: Channel::Xrotation, ..k };
        let e = warp(&one, &opts(vec![], vec![k1])).unwrap_err();
        assert!(matches!(e, WarpError::NoSuchChannel { .. }), "{e}");
        println!("{e}");
        assert!(matches!(
            warp(&bvh, &opts(vec![], vec![KeyConstraint { frame: 19, ..k }])),
            Err(WarpError::KeyFrameOutOfRange { last: 18, .. })
        ));
        // With the clip slowed, frame 19 exists.
        assert!(warp(&bvh, &opts(vec![tc(10.0, 20.0)], vec![KeyConstraint { frame: 19, ..k }])).is_ok());
        assert!(matches!(warp(&bvh, &opts(vec![], vec![k, k])), Err(WarpError::DuplicateKey { .. })));
        assert!(matches!(
            warp(&bvh, &opts(vec![], vec![KeyConstraint { value: f64::INFINITY, ..k }])),
            Err(WarpError::BadValue { .. })
        ));
        assert!(matches!(
            warp(&bvh, &opts(vec![], vec![KeyConstraint { joint: 99, ..k }])),
            Err(WarpError::NoSuchJoint { .. })
        ));
        let mut zero = bvh.clone();
        let col = key_column(&bvh, &k).unwrap();
        zero.frames[5][col] = 0.0;
        let e = warp(&zero, &opts(vec![], vec![KeyConstraint { kind: KeyKind::Scale, ..k }])).unwrap_err();
        assert!(matches!(e, WarpError::ScaleOfZero { .. }), "{e}");
        let e = warp(&bvh, &WarpOptions { times: vec![], keys: vec![k], outside: Outside::Fade { frames: 0.5 } });
        assert!(matches!(e, Err(WarpError::BadFade(_))));
        let mut empty = bvh.clone();
        empty.frames.clear();
        assert_eq!(warp(&empty, &opts(vec![], vec![])).unwrap_err(), WarpError::Empty);
    }
}
