//! Motion signal processing (Bruderlin and Williams, "Motion signal processing", SIGGRAPH 1995):
//! every degree of freedom of a motion is a signal over frames, split into frequency bands that are
//! re-weighted by user gains and summed back.
//!
//! # The filter bank
//!
//! `G_0` is the signal; `G_{k+1} = G_k * w_k`, where `w_k` is the kernel
//! [`KERNEL`] `(1/16, 1/4, 3/8, 1/4, 1/16)` expanded by `2^k` (taps `2^k` frames apart, zeros
//! between them: the "a trous" scheme of Burt and Adelson's Gaussian pyramid without decimation, so
//! every level keeps one value per frame). Band `k` is `L_k = G_k - G_{k+1}` for `k < K`, and the DC
//! band is `G_K`. The kernel's frequency response is `cos^4(w/2)`, so band `k` is a band-pass centred
//! near `pi / 2^(k+1)` radians per frame; band 0 is the finest.
//!
//! The number of band-pass levels `K` is the largest for which the widest kernel fits the signal:
//! level `k` reaches `2^(k+1)` frames either side, so `K = floor(log2(frames - 1))` and
//! [`band_count`] is `K + 1` (the DC band included). A caller may ask for fewer.
//!
//! Reconstruction: `out = sum_k g_k L_k + g_K G_K`. It is evaluated as
//! `G_0 + sum_k (g_k - 1) L_k + (g_K - 1) G_K`, which is the same sum (the `L_k` telescope to
//! `G_0 - G_K`) but gives the input back bit for bit when every gain is 1.
//!
//! # Boundaries
//!
//! The wide kernels reach past the ends of the clip. Bruderlin and Williams discuss two extensions:
//! reflecting the signal about its end and holding the end value. Both break the signal's slope at
//! the end (reflection mirrors it, holding flattens it), so a drifting DOF such as the root's forward
//! translation gets a corner there, and that corner lands in the fine bands: boosting them then makes
//! a bump at the clip's ends. The default here, [`Boundary::PointReflect`], reflects the signal
//! through its end *point* (`x(-t) = 2 x(0) - x(t)`): the extension keeps the value and the slope at
//! the end, and since the kernel is symmetric and sums to one, a linear trend passes through every
//! level unchanged and stays entirely in the DC band. The two published extensions are available as
//! [`Boundary::Reflect`] and [`Boundary::Hold`].
//!
//! # Rotations
//!
//! A joint with three rotation channels about distinct axes is filtered in the **exponential map
//! around a per-joint reference**: with `q_ref` the joint's mean rotation over the clip (the
//! normalised sum of its sign-aligned quaternions, the rotation nearest all of them in the chordal
//! sense), each frame's `v(t) = log(q_ref^-1 q(t))` (a rotation vector, in degrees) is three signals,
//! and the filtered rotation is `q_ref exp(v'(t))`, written back as Euler angles nearest the input's
//! (so the channels stay continuous and unit gains give the input back). Why not the Euler angles
//! themselves: three Euler angles are coupled, filtering them one by one gives rotations that depend
//! on the channel order and go wild near gimbal lock; the rotation vector around a nearby reference is
//! a smooth chart in which distances are close to rotation angles, so smoothing it smooths the
//! rotation. The chart is valid while the joint stays less than half a turn from its reference, so a
//! joint that goes further from its mean than [`MAX_EXP_MAP_DEG`] on some frame (a root that turns
//! around), and a joint whose rotation channels are not three distinct axes, fall back to its Euler
//! channels as separate signals, each unwrapped (360-degree jumps removed) before filtering; the
//! filtered change is added to the channel as written, so its wrapping is kept.
//!
//! Position channels are plain signals (in the file's unit).

use nalgebra::{UnitQuaternion, Vector3};

use super::rotation::{joint_channels, local_rotation, set_local_rotation, unwrap_degrees};
use crate::formats::bvh::Bvh;

/// The Bruderlin and Williams smoothing kernel (B-spline of order 4, a binomial): taps at -2..=2.
pub const KERNEL: [f64; 5] = [1.0 / 16.0, 1.0 / 4.0, 3.0 / 8.0, 1.0 / 4.0, 1.0 / 16.0];

/// Largest distance (degrees) a joint's rotation may have from its mean on any frame for the joint to
/// be filtered in the exponential map (else its Euler channels are filtered one by one): 162 degrees,
/// 0.9 of a half turn, keeps clear of the chart's singular shell at 180 degrees.
pub const MAX_EXP_MAP_DEG: f64 = 162.0;

/// How a signal is extended past its ends for the wide kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Boundary {
    /// Reflected through the end point, `x(-t) = 2 x(0) - x(t)`: value and slope continuous, linear
    /// trends kept whole in the DC band (the default; see the module docs).
    #[default]
    PointReflect,
    /// Mirrored about the end sample, `x(-t) = x(t)` (Bruderlin and Williams' "reflect").
    Reflect,
    /// The end value held, `x(-t) = x(0)` (Bruderlin and Williams' "keep the signal constant").
    Hold,
}

impl Boundary {
    /// Parse `point-reflect`, `reflect` or `hold`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "point-reflect" => Some(Boundary::PointReflect),
            "reflect" => Some(Boundary::Reflect),
            "hold" => Some(Boundary::Hold),
            _ => None,
        }
    }

    /// The name [`Boundary::parse`] takes.
    pub fn name(self) -> &'static str {
        match self {
            Boundary::PointReflect => "point-reflect",
            Boundary::Reflect => "reflect",
            Boundary::Hold => "hold",
        }
    }
}

/// What is wrong with a band-filtering request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BandsError {
    /// No gains at all.
    #[error("no gains given: give one gain per band, finest first (e.g. 1,1,2 boosts band 2)")]
    NoGains,
    /// A gain that is not a finite number.
    #[error("gain {index} is {value}: every gain must be a finite number")]
    BadGain {
        /// 0-based position in the list.
        index: usize,
        /// The value.
        value: f64,
    },
    /// More gains than the clip has bands.
    #[error("{given} gains given but a clip of {frames} frames has only {bands} bands (band 0 finest, band {last} the DC)", last = bands.saturating_sub(1))]
    TooManyGains {
        /// Gains given.
        given: usize,
        /// Bands available.
        bands: usize,
        /// Frames in the clip.
        frames: usize,
    },
    /// More bands asked for than the signal's length allows.
    #[error("{requested} bands asked for, but {frames} frames allow at most {max}")]
    TooManyBands {
        /// Bands requested.
        requested: usize,
        /// The most [`band_count`] allows.
        max: usize,
        /// Signal length.
        frames: usize,
    },
    /// Zero bands asked for.
    #[error("at least one band (the DC) is needed")]
    NoBands,
    /// A clip without frames.
    #[error("the clip has no frames: nothing to filter")]
    Empty,
    /// A frame row of the wrong length, or a value that is not finite.
    #[error("frame {frame}: {what}")]
    BadFrame {
        /// 0-based frame.
        frame: usize,
        /// What is wrong.
        what: String,
    },
}

/// How many bands (band-pass levels plus the DC band) a signal of `frames` samples has: the widest
/// kernel of level `k` reaches `2^(k+1)` frames either side and must fit the signal, so the count is
/// `floor(log2(frames - 1)) + 1` (1 for 0, 1 or 2 frames: only the DC).
pub fn band_count(frames: usize) -> usize {
    if frames < 3 {
        return 1;
    }
    let span = frames - 1;
    (usize::BITS - 1 - span.leading_zeros()) as usize + 1
}

/// A signal split into bands.
#[derive(Debug, Clone, PartialEq)]
pub struct Bands {
    /// The signal itself (`G_0`).
    pub signal: Vec<f64>,
    /// Band-pass bands `L_0 .. L_{K-1}`, finest first.
    pub bandpass: Vec<Vec<f64>>,
    /// The DC band `G_K`.
    pub dc: Vec<f64>,
}

impl Bands {
    /// Number of bands, the DC included (`K + 1`).
    pub fn count(&self) -> usize {
        self.bandpass.len() + 1
    }

    /// Band `k` (`k == count() - 1` is the DC band).
    pub fn band(&self, k: usize) -> Option<&[f64]> {
        if k < self.bandpass.len() {
            self.bandpass.get(k).map(Vec::as_slice)
        } else if k == self.bandpass.len() {
            Some(&self.dc)
        } else {
            None
        }
    }

    /// Energy (sum of squares over frames) of each band, finest first, the DC last.
    pub fn energies(&self) -> Vec<f64> {
        (0..self.count()).map(|k| self.band(k).map_or(0.0, |b| b.iter().map(|v| v * v).sum())).collect()
    }

    /// The change `sum_k (g_k - 1) band_k` that the gains make (exactly zero for unit gains). Gains
    /// past the end of `gains` are 1.
    pub fn delta(&self, gains: &[f64]) -> Vec<f64> {
        let mut d = vec![0.0; self.signal.len()];
        for (k, &g) in gains.iter().enumerate().take(self.count()) {
            // (g - 1) * v is exactly 0 for g = 1, so unit gains leave d exactly 0.
            if let Some(b) = self.band(k) {
                for (x, v) in d.iter_mut().zip(b) {
                    *x += (g - 1.0) * v;
                }
            }
        }
        d
    }

    /// `sum_k g_k band_k`, evaluated as the signal plus [`Bands::delta`] (the input exactly for unit
    /// gains).
    pub fn reconstruct(&self, gains: &[f64]) -> Vec<f64> {
        let d = self.delta(gains);
        self.signal.iter().zip(d).map(|(s, d)| s + d).collect()
    }
}

/// One level of the filter bank: `input` convolved with [`KERNEL`] expanded by `step`, the ends
/// extended by `boundary`. Requires `2 * step <= input.len() - 1` (else the reflection is clamped).
fn smooth(input: &[f64], step: usize, boundary: Boundary) -> Vec<f64> {
    let n = input.len();
    let last = n as isize - 1;
    let value = |i: isize| -> f64 {
        let at = |i: isize| input[i.clamp(0, last) as usize];
        if (0..=last).contains(&i) {
            return at(i);
        }
        match boundary {
            Boundary::Hold => at(i),
            Boundary::Reflect => {
                if i < 0 {
                    at(-i)
                } else {
                    at(2 * last - i)
                }
            }
            Boundary::PointReflect => {
                if i < 0 {
                    2.0 * at(0) - at(-i)
                } else {
                    2.0 * at(last) - at(2 * last - i)
                }
            }
        }
    };
    let s = step as isize;
    (0..n as isize).map(|i| KERNEL.iter().enumerate().map(|(t, w)| w * value(i + (t as isize - 2) * s)).sum()).collect()
}

/// [`decompose_with`] with the default boundary ([`Boundary::PointReflect`]).
///
/// # Errors
///
/// As [`decompose_with`].
pub fn decompose(signal: &[f64], bands: usize) -> Result<Bands, BandsError> {
    decompose_with(signal, bands, Boundary::default())
}

/// Split `signal` into `bands` bands (`bands - 1` band-pass levels and the DC band).
///
/// # Errors
///
/// [`BandsError::NoBands`] for 0, [`BandsError::TooManyBands`] above [`band_count`], and
/// [`BandsError::Empty`] for an empty signal.
pub fn decompose_with(signal: &[f64], bands: usize, boundary: Boundary) -> Result<Bands, BandsError> {
    if signal.is_empty() {
        return Err(BandsError::Empty);
    }
    if bands == 0 {
        return Err(BandsError::NoBands);
    }
    let max = band_count(signal.len());
    if bands > max {
        return Err(BandsError::TooManyBands { requested: bands, max, frames: signal.len() });
    }
    let mut g = signal.to_vec();
    let mut bandpass = Vec::with_capacity(bands - 1);
    for k in 0..bands - 1 {
        let next = smooth(&g, 1 << k, boundary);
        bandpass.push(g.iter().zip(&next).map(|(a, b)| a - b).collect());
        g = next;
    }
    Ok(Bands { signal: signal.to_vec(), bandpass, dc: g })
}

/// Options of [`apply`].
#[derive(Debug, Clone, PartialEq)]
pub struct BandsOptions {
    /// Gain per band, finest first; band `count - 1` is the DC band. Missing gains are 1.
    pub gains: Vec<f64>,
    /// Number of bands (DC included); `None`: [`band_count`] of the clip.
    pub bands: Option<usize>,
    /// End extension.
    pub boundary: Boundary,
}

/// Energy of one band over all DOFs of a motion, before and after filtering.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct BandEnergy {
    /// The gain applied.
    pub gain: f64,
    /// Rotation DOFs (exponential-map components and fallback Euler channels), degrees squared.
    pub rotation_before: f64,
    /// The same, measured on the output (decomposed again with the same references).
    pub rotation_after: f64,
    /// Position channels, the file's length unit squared.
    pub position_before: f64,
    /// The same, on the output.
    pub position_after: f64,
}

/// What [`apply`] did.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct BandsReport {
    /// Frames in the clip.
    pub frames: usize,
    /// Bands used (DC included).
    pub bands: usize,
    /// The boundary extension's name.
    pub boundary: &'static str,
    /// Joints filtered in the exponential map.
    pub exp_map_joints: Vec<String>,
    /// Joints whose rotation channels were filtered as separate unwrapped Euler signals.
    pub euler_joints: Vec<String>,
    /// Per band, finest first, the DC last.
    pub energy: Vec<BandEnergy>,
}

/// [`apply`] with default options: the gains, all bands the clip allows, point reflection.
///
/// # Errors
///
/// As [`apply`].
pub fn apply_gains(bvh: &Bvh, gains: &[f64]) -> Result<Bvh, BandsError> {
    apply(bvh, &BandsOptions { gains: gains.to_vec(), bands: None, boundary: Boundary::default() }).map(|(b, _)| b)
}

/// One DOF signal of a motion.
enum Dof {
    /// A channel filtered as it is (positions; angles unwrapped first): its column.
    Channel { column: usize, rotation: bool },
    /// A joint filtered in the exponential map around `reference`.
    ExpMap { joint: usize, reference: UnitQuaternion<f64> },
}

/// The rotation vector (degrees) of `q_ref^-1 q`, of its whole-turn equivalents `u (angle + 360 k)`
/// the one nearest `prev` (so the signal stays continuous even past half a turn).
fn log_near(reference: &UnitQuaternion<f64>, q: &UnitQuaternion<f64>, prev: Option<&Vector3<f64>>) -> Vector3<f64> {
    let v = (reference.inverse() * q).scaled_axis() * (180.0 / std::f64::consts::PI);
    let Some(p) = prev else { return v };
    let angle = v.norm();
    let axis = if angle > 1e-12 {
        v / angle
    } else {
        // Near the identity the axis is arbitrary: take the previous one.
        let pn = p.norm();
        if pn > 1e-12 {
            p / pn
        } else {
            return v;
        }
    };
    let k = ((axis.dot(p) - angle) / 360.0).round();
    axis * (angle + 360.0 * k)
}

fn exp_deg(reference: &UnitQuaternion<f64>, v: &Vector3<f64>) -> UnitQuaternion<f64> {
    reference * UnitQuaternion::from_scaled_axis(v * (std::f64::consts::PI / 180.0))
}

/// The chordal mean of a joint's rotations over the clip (the first frame's when degenerate).
fn mean_rotation(rotations: &[UnitQuaternion<f64>]) -> UnitQuaternion<f64> {
    let Some(first) = rotations.first() else { return UnitQuaternion::identity() };
    let mut sum = nalgebra::Vector4::zeros();
    for q in rotations {
        let c = q.coords;
        sum += if c.dot(&first.coords) < 0.0 { -c } else { c };
    }
    if sum.norm() < 1e-9 * rotations.len() as f64 {
        return *first;
    }
    UnitQuaternion::new_normalize(nalgebra::Quaternion::from(sum))
}

/// How each DOF of `bvh` is filtered, and which joints use which rotation representation.
fn plan(bvh: &Bvh) -> (Vec<Dof>, Vec<String>, Vec<String>) {
    let mut dofs = Vec::new();
    let (mut exp_joints, mut euler_joints) = (Vec::new(), Vec::new());
    for (j, joint) in bvh.joints.iter().enumerate() {
        let ch = joint_channels(joint);
        for &column in &ch.position_columns {
            dofs.push(Dof::Channel { column, rotation: false });
        }
        if ch.rotation_columns.is_empty() {
            continue;
        }
        let mut exp = None;
        if ch.three_axes().is_some() {
            let rotations: Vec<UnitQuaternion<f64>> = bvh.frames.iter().map(|r| local_rotation(bvh, r, j)).collect();
            let reference = mean_rotation(&rotations);
            let worst = rotations.iter().map(|q| reference.angle_to(q).to_degrees()).fold(0.0, f64::max);
            if worst <= MAX_EXP_MAP_DEG {
                exp = Some(reference);
            }
        }
        match exp {
            Some(reference) => {
                exp_joints.push(joint.name.clone());
                dofs.push(Dof::ExpMap { joint: j, reference });
            }
            None => {
                euler_joints.push(joint.name.clone());
                for &column in &ch.rotation_columns {
                    dofs.push(Dof::Channel { column, rotation: true });
                }
            }
        }
    }
    (dofs, exp_joints, euler_joints)
}

/// The signals of one DOF: one for a channel, three (rotation vector components) for a joint.
fn dof_signals(bvh: &Bvh, dof: &Dof) -> Vec<Vec<f64>> {
    match dof {
        Dof::Channel { column, rotation } => {
            let mut s: Vec<f64> = bvh.frames.iter().map(|r| r.get(*column).copied().unwrap_or(0.0)).collect();
            if *rotation {
                unwrap_degrees(&mut s);
            }
            vec![s]
        }
        Dof::ExpMap { joint, reference } => {
            let mut out: Vec<Vec<f64>> = (0..3).map(|_| Vec::with_capacity(bvh.frames.len())).collect();
            let mut prev: Option<Vector3<f64>> = None;
            for row in &bvh.frames {
                let v = log_near(reference, &local_rotation(bvh, row, *joint), prev.as_ref());
                for (o, x) in out.iter_mut().zip(v.iter()) {
                    o.push(*x);
                }
                prev = Some(v);
            }
            out
        }
    }
}

fn validate_gains(gains: &[f64], bands: usize, frames: usize) -> Result<(), BandsError> {
    if gains.is_empty() {
        return Err(BandsError::NoGains);
    }
    if let Some((index, &value)) = gains.iter().enumerate().find(|(_, g)| !g.is_finite()) {
        return Err(BandsError::BadGain { index, value });
    }
    if gains.len() > bands {
        return Err(BandsError::TooManyGains { given: gains.len(), bands, frames });
    }
    Ok(())
}

/// Filter every DOF of `bvh` into bands, weight them by the gains and sum them back (see the module
/// docs for rotations and boundaries). Returns the edited motion and a report of each band's energy
/// before and after (the "after" measured by decomposing the output again).
///
/// # Errors
///
/// No frames, no gains, a non-finite gain, more gains than bands, more bands than the clip allows,
/// a frame row of the wrong width or a non-finite value.
pub fn apply(bvh: &Bvh, options: &BandsOptions) -> Result<(Bvh, BandsReport), BandsError> {
    apply_with_progress(bvh, options, &mut |_, _| {})
}

/// [`apply`], calling `progress(done, total)` after each DOF of the filtering pass and of the
/// measuring pass (`total` = twice the DOFs), for a caller that shows progress on long clips.
///
/// # Errors
///
/// As [`apply`].
pub fn apply_with_progress(
    bvh: &Bvh,
    options: &BandsOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(Bvh, BandsReport), BandsError> {
    let n = bvh.frames.len();
    if n == 0 {
        return Err(BandsError::Empty);
    }
    if let Some((frame, what)) = super::bad_frame(bvh) {
        return Err(BandsError::BadFrame { frame, what });
    }
    let max = band_count(n);
    let bands = options.bands.unwrap_or(max);
    if bands == 0 {
        return Err(BandsError::NoBands);
    }
    if bands > max {
        return Err(BandsError::TooManyBands { requested: bands, max, frames: n });
    }
    validate_gains(&options.gains, bands, n)?;
    let gains = &options.gains;
    let (dofs, exp_map_joints, euler_joints) = plan(bvh);
    let mut energy: Vec<BandEnergy> = (0..bands)
        .map(|k| BandEnergy { gain: gains.get(k).copied().unwrap_or(1.0), ..BandEnergy::default() })
        .collect();
    let mut out = bvh.clone();
    let total = 2 * dofs.len();
    for (done, dof) in dofs.iter().enumerate() {
        progress(done, total);
        let signals = dof_signals(bvh, dof);
        let mut deltas = Vec::with_capacity(signals.len());
        for s in &signals {
            let b = decompose_with(s, bands, options.boundary)?;
            for (e, v) in energy.iter_mut().zip(b.energies()) {
                match dof {
                    Dof::Channel { rotation: false, .. } => e.position_before += v,
                    _ => e.rotation_before += v,
                }
            }
            deltas.push(b.delta(gains));
        }
        match dof {
            Dof::Channel { column, .. } => {
                if let Some(d) = deltas.first() {
                    for (row, d) in out.frames.iter_mut().zip(d) {
                        if let Some(v) = row.get_mut(*column) {
                            *v += d;
                        }
                    }
                }
            }
            Dof::ExpMap { joint, reference } => {
                for (f, row) in out.frames.iter_mut().enumerate() {
                    let d = Vector3::from_fn(|c, _| deltas.get(c).and_then(|d| d.get(f)).copied().unwrap_or(0.0));
                    if d == Vector3::zeros() {
                        // The rotation is unchanged: keep the angles as written.
                        continue;
                    }
                    let v = Vector3::from_fn(|c, _| signals.get(c).and_then(|s| s.get(f)).copied().unwrap_or(0.0));
                    let q = exp_deg(reference, &(v + d));
                    set_local_rotation(bvh, row, *joint, &q)
                        .map_err(|e| BandsError::BadFrame { frame: f, what: e.to_string() })?;
                }
            }
        }
    }
    // Energies of the output, decomposed again with the same plan (same references).
    for (done, dof) in dofs.iter().enumerate() {
        progress(dofs.len() + done, total);
        for s in dof_signals(&out, dof) {
            let b = decompose_with(&s, bands, options.boundary)?;
            for (e, v) in energy.iter_mut().zip(b.energies()) {
                match dof {
                    Dof::Channel { rotation: false, .. } => e.position_after += v,
                    _ => e.rotation_after += v,
                }
            }
        }
    }
    progress(total, total);
    let report =
        BandsReport { frames: n, bands, boundary: options.boundary.name(), exp_map_joints, euler_joints, energy };
    Ok((out, report))
}

/// Parse a gain list `G0,G1,...` (finest band first; spaces allowed around the commas).
///
/// # Errors
///
/// An empty list, or an entry that is not a finite number (its position and text).
pub fn parse_gains(text: &str) -> Result<Vec<f64>, String> {
    if text.trim().is_empty() {
        return Err("no gains given: give one gain per band, finest first, e.g. --gains 1,1,2".into());
    }
    text.split(',')
        .enumerate()
        .map(|(i, t)| match t.trim().parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!("gain {i} is `{}`: every gain must be a finite number (e.g. --gains 1,1,2)", t.trim())),
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::formats::asf_amc::read_amc;
    use crate::motion::rotation::world_positions;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;

    use crate::formats::reference_bvhs;

    /// Frequency response of band `k` (of `bands`) at `w` radians per frame: the kernel's response
    /// is `cos^4(w/2)`, expanded by `2^i` it is `cos^4(2^i w / 2)`.
    fn band_response(k: usize, bands: usize, w: f64) -> f64 {
        let h = |i: usize| ((2f64.powi(i as i32) * w) / 2.0).cos().powi(4);
        let low: f64 = (0..k).map(h).product();
        if k + 1 == bands {
            low
        } else {
            low * (1.0 - h(k))
        }
    }

    #[test]
    fn band_count_is_the_widest_kernel_that_fits() {
        for (n, want) in [(0, 1), (1, 1), (2, 1), (3, 2), (4, 2), (5, 3), (8, 3), (9, 4), (994, 10), (195, 8), (19, 5)]
        {
            assert_eq!(band_count(n), want, "{n} frames");
        }
        // Level k (k < count - 1) reaches 2^(k+1) frames either side, which must be <= n - 1: the
        // deepest level (k = count - 2) reaches 2^(count - 1) < n, the next one would not fit.
        for n in 3..600usize {
            let levels = band_count(n) - 1;
            assert!(1usize << levels < n, "{n}");
            assert!(1usize << (levels + 1) >= n, "{n}");
            let s: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).sin()).collect();
            assert!(decompose(&s, band_count(n)).is_ok());
            assert!(matches!(decompose(&s, band_count(n) + 1), Err(BandsError::TooManyBands { .. })));
        }
        assert_eq!(decompose(&[], 1), Err(BandsError::Empty));
        assert_eq!(decompose(&[1.0], 0), Err(BandsError::NoBands));
    }

    #[test]
    fn bands_have_the_a_trous_frequency_response() {
        // Away from the ends (further than the deepest cumulative kernel reaches, 2^(K+1) - 2 frames),
        // band k of a sinusoid is the sinusoid times the band's response (the kernel is symmetric:
        // zero phase). Checked to 1e-12 of the amplitude: the filters are sums of at most ~50 products
        // of O(1) values, rounding ~1e-15 each.
        let n = 2048;
        let bands = 8;
        let reach = (1usize << bands) - 2;
        for w in [0.02, 0.05, 0.1, 0.3, 0.7, 1.5, 2.5] {
            let s: Vec<f64> = (0..n).map(|i| (w * i as f64 + 0.4).sin()).collect();
            let b = decompose(&s, bands).unwrap();
            for k in 0..bands {
                let r = band_response(k, bands, w);
                let band = b.band(k).unwrap();
                let worst = (reach..n - reach).map(|i| (band[i] - r * s[i]).abs()).fold(0.0, f64::max);
                assert!(worst < 1e-12, "w {w} band {k}: response {r}, worst deviation {worst:e}");
            }
        }
    }

    #[test]
    fn point_reflection_keeps_linear_trends_in_the_dc_band() {
        // A ramp (a root walking forward): with point reflection every band-pass band is zero (to
        // rounding: values up to 1e3, 1e-9 is ~1e4 ulps); mirroring puts a corner at each end that
        // shows up in the fine bands, holding a step.
        let n = 300;
        let s: Vec<f64> = (0..n).map(|i| 3.7 * i as f64 - 20.0).collect();
        let max_band = |boundary| {
            let b = decompose_with(&s, band_count(n), boundary).unwrap();
            b.bandpass.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()))
        };
        let point = max_band(Boundary::PointReflect);
        let mirror = max_band(Boundary::Reflect);
        let hold = max_band(Boundary::Hold);
        println!("ramp: largest band-pass value: point-reflect {point:e}, reflect {mirror:.3}, hold {hold:.3}");
        assert!(point < 1e-9);
        assert!(mirror > 1.0 && hold > 1.0);
    }

    #[test]
    fn unit_gains_give_every_reference_clip_back() {
        for (name, bvh) in reference_bvhs() {
            for gains in [vec![1.0], vec![1.0; band_count(bvh.frames.len())]] {
                for boundary in [Boundary::PointReflect, Boundary::Reflect, Boundary::Hold] {
                    let opts = BandsOptions { gains: gains.clone(), bands: None, boundary };
                    let (out, report) = apply(&bvh, &opts).unwrap();
                    // Exact: the reconstruction adds (g - 1) * band = 0 to each value.
                    assert_eq!(out.frames, bvh.frames, "{name}");
                    assert_eq!(report.bands, band_count(bvh.frames.len()));
                    for (k, e) in report.energy.iter().enumerate() {
                        // The output is the input, so its bands' energies are the same numbers.
                        assert_eq!(e.rotation_before.to_bits(), e.rotation_after.to_bits(), "{name} band {k}");
                        assert_eq!(e.position_before.to_bits(), e.position_after.to_bits(), "{name} band {k}");
                    }
                }
            }
            println!("{name}: {} frames, {} bands: identity", bvh.frames.len(), band_count(bvh.frames.len()));
        }
    }

    #[test]
    fn published_sum_of_bands_is_the_signal() {
        // sum_k L_k + G_K, summed as published (not through the exact delta form), equals the
        // signal within 1e-9 of its largest magnitude (relative: values reach ~1e3 (cm, degrees);
        // ~10 additions with rounding 1e-16 each stay near 1e-13): on every reference BVH channel and on
        // every AMC DOF of the reference ASF/AMC clips.
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let mut signals: Vec<(String, Vec<f64>)> = Vec::new();
        for (name, bvh) in reference_bvhs() {
            for c in 0..bvh.channel_count() {
                signals.push((format!("{name} column {c}"), bvh.frames.iter().map(|r| r[c]).collect()));
            }
        }
        for amc_name in ["cmu_02_01.amc", "pirouette.amc", "charleston1.amc"] {
            let amc = read_amc(&std::fs::read_to_string(dir.join("asf-amc").join(amc_name)).unwrap()).unwrap();
            let first = &amc.frames[0];
            for (bone, values) in &first.values {
                for d in 0..values.len() {
                    let s: Vec<f64> = amc.frames.iter().map(|f| f.get(bone).map_or(0.0, |v| v[d])).collect();
                    signals.push((format!("{amc_name} {bone}[{d}]"), s));
                }
            }
        }
        let mut worst = 0.0f64;
        for (what, s) in &signals {
            let b = decompose(s, band_count(s.len())).unwrap();
            let scale = s.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            for (i, &x) in s.iter().enumerate() {
                let sum: f64 = b.bandpass.iter().map(|l| l[i]).sum::<f64>() + b.dc[i];
                let e = (sum - x).abs() / scale;
                worst = worst.max(e);
                assert!(e <= 1e-9, "{what} frame {i}: {sum} vs {x}");
            }
            assert_eq!(b.reconstruct(&[1.0]), *s, "{what}: exact form");
        }
        println!("{} signals: largest |sum of bands - signal| / scale = {worst:e}", signals.len());
        assert!(signals.len() > 300);
    }

    #[test]
    fn exp_map_round_trip_is_exact_without_the_shortcut() {
        // The path a changed rotation takes: v = log(q_ref^-1 q), back through q_ref exp(v), written as
        // Euler angles nearest the input's. For the unchanged v the angles come back within 1e-9
        // degrees except near gimbal lock, where Euler angles are ill-conditioned; there the forward
        // kinematics are compared instead (1e-9 of the skeleton's extent: double rounding is ~1e-15).
        for (name, bvh) in reference_bvhs() {
            let (dofs, exp_joints, _) = plan(&bvh);
            let mut worst_deg = 0.0f64;
            let mut worst_pos = 0.0f64;
            let mut out = bvh.clone();
            for dof in &dofs {
                let Dof::ExpMap { joint, reference } = dof else { continue };
                let signals = dof_signals(&bvh, dof);
                for (f, row) in out.frames.iter_mut().enumerate() {
                    let v = Vector3::new(signals[0][f], signals[1][f], signals[2][f]);
                    set_local_rotation(&bvh, row, *joint, &exp_deg(reference, &v)).unwrap();
                }
            }
            for (a, b) in bvh.frames.iter().zip(&out.frames) {
                for (x, y) in a.iter().zip(b) {
                    worst_deg = worst_deg.max((x - y).abs());
                }
                let pa = world_positions(&bvh, a);
                let pb = world_positions(&bvh, b);
                let extent = pa.iter().fold(1.0f64, |m, p| m.max(p.coords.amax()));
                for (p, q) in pa.iter().zip(&pb) {
                    worst_pos = worst_pos.max((p - q).amax() / extent);
                }
            }
            println!(
                "{name}: {} exp-map joints, worst angle change {worst_deg:e} deg, worst FK change {worst_pos:e}",
                exp_joints.len()
            );
            assert!(worst_pos <= 1e-9, "{name}");
            assert!(worst_deg <= 1e-9, "{name}");
        }
    }

    fn peak_frequencies(bands: usize) -> Vec<f64> {
        (0..bands - 1)
            .map(|k| {
                (1..4000)
                    .map(|i| i as f64 * PI / 4000.0)
                    .max_by(|a, b| band_response(k, bands, *a).total_cmp(&band_response(k, bands, *b)))
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn boosting_one_band_scales_what_lies_in_it() {
        // A sinusoid at frequency w, band k boosted by g: away from the ends the output is the input
        // times 1 + (g - 1) B_k(w) (B_k the band's response; the bands sum to 1), to 1e-12 of the
        // amplitude (rounding). At band k's peak that factor is largest; the printed matrix is the
        // leakage: how much a sinusoid centred in band j is scaled when band k is boosted.
        let n = 2048;
        let bands = 7;
        let reach = (1usize << bands) - 2;
        let g = 2.0;
        let peaks = peak_frequencies(bands);
        for (j, &w) in peaks.iter().enumerate() {
            let s: Vec<f64> = (0..n).map(|i| 1.3 * (w * i as f64 + 0.2).sin()).collect();
            let b = decompose(&s, bands).unwrap();
            let mut row = Vec::new();
            for k in 0..bands {
                let mut gains = vec![1.0; bands];
                gains[k] = g;
                let out = b.reconstruct(&gains);
                let factor = 1.0 + (g - 1.0) * band_response(k, bands, w);
                let worst = (reach..n - reach).map(|i| (out[i] - factor * s[i]).abs()).fold(0.0, f64::max);
                assert!(worst < 1e-12, "sinusoid of band {j}, band {k} boosted: {worst:e}");
                row.push(format!("{factor:.3}"));
            }
            println!("sinusoid at band {j}'s peak (w = {w:.4}): amplitude factor with band k x{g}: {row:?}");
            // Centred in band j, it is scaled most when band j is boosted.
            let own = band_response(j, bands, w);
            assert!((0..bands).all(|k| band_response(k, bands, w) <= own));
        }
    }

    #[test]
    fn boosting_one_band_scales_its_measured_energy() {
        // One sinusoid per band at the band's peak, seeded random amplitudes and phases. Band k is
        // boosted by g = 2, and the output decomposed again: each band's measured energy is the
        // prediction sum_i (A_i^2 m / 2) (B_j(w_i) (1 + (g - 1) B_k(w_i)))^2 over the m interior frames
        // within 3% (cross terms between the sinusoids, ~1/(m dw) <= 1%). The bands overlap (each
        // band's peak response is ~0.5, its neighbours' 0.27 and 0.13 there), so the boosted band's
        // measured energy grows by ~2.5x, not g^2 = 4: g^2 holds for the band as edited (g L_k), the
        // difference is the leakage, printed.
        let n = 4096;
        let bands = 7;
        let g = 2.0;
        let peaks = peak_frequencies(bands);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let parts: Vec<(f64, f64, f64)> =
            peaks.iter().map(|&w| (w, rng.gen_range(0.5..2.0), rng.gen_range(0.0..2.0 * PI))).collect();
        let s: Vec<f64> = (0..n).map(|i| parts.iter().map(|(w, a, p)| a * (w * i as f64 + p).sin()).sum()).collect();
        // Energies over the interior only, clear of the ends by the deepest kernel's reach.
        let reach = (1usize << bands) - 2;
        let interior = |b: &Bands| -> Vec<f64> {
            (0..b.count()).map(|k| b.band(k).unwrap()[reach..n - reach].iter().map(|v| v * v).sum()).collect()
        };
        let before = decompose(&s, bands).unwrap();
        let e0 = interior(&before);
        for k in 0..bands - 1 {
            let mut gains = vec![1.0; bands];
            gains[k] = g;
            let e1 = interior(&decompose(&before.reconstruct(&gains), bands).unwrap());
            let mut ratios = Vec::new();
            for j in 0..bands - 1 {
                let predicted: f64 = parts
                    .iter()
                    .map(|(w, a, _)| {
                        let r = band_response(j, bands, *w) * (1.0 + (g - 1.0) * band_response(k, bands, *w));
                        a * a * (n - 2 * reach) as f64 / 2.0 * r * r
                    })
                    .sum();
                assert!((e1[j] - predicted).abs() < 0.03 * predicted, "boost {k}, band {j}: {} vs {predicted}", e1[j]);
                ratios.push(e1[j] / e0[j]);
            }
            let text: Vec<String> = ratios.iter().map(|r| format!("{r:.2}")).collect();
            println!("band {k} x{g}: measured energy ratio per band {text:?}");
            // Every band's energy grows by a factor in [1, g^2], the boosted band's the most.
            let own = ratios[k];
            assert!(ratios.iter().all(|&r| (0.99..=g * g * 1.01).contains(&r) && r <= own + 1e-12));
        }
    }

    /// Energy of `s` at frequencies above `w` (radians per frame), by a direct DFT.
    fn energy_above(s: &[f64], w: f64) -> f64 {
        let n = s.len();
        let mean = s.iter().sum::<f64>() / n as f64;
        (1..n / 2)
            .filter(|&m| 2.0 * PI * m as f64 / n as f64 > w)
            .map(|m| {
                let wm = 2.0 * PI * m as f64 / n as f64;
                let (re, im) = s.iter().enumerate().fold((0.0, 0.0), |(re, im), (i, x)| {
                    (re + (x - mean) * (wm * i as f64).cos(), im - (x - mean) * (wm * i as f64).sin())
                });
                re * re + im * im
            })
            .sum()
    }

    #[test]
    fn zero_gains_on_fine_bands_smooth() {
        // A slow motion (period 100 frames) plus seeded white noise of sigma 0.2. Gains 0 on bands 0
        // and 1 remove the noise above pi/4 rad/frame: the band-pass 0 and 1 responses together are
        // 1 - cos^4(w/2) cos^4(w): at w = pi/4 the residual response is 0.52, at pi/2 0.02, so the
        // energy above pi/4 must drop by more than 10x. The slow sinusoid's response is
        // cos^4(w/2) cos^4(w) = 0.984 at w = 2 pi/100, so its amplitude stays within 3%.
        let n = 1024;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(42);
        let w0 = 2.0 * PI / 100.0;
        let clean: Vec<f64> = (0..n).map(|i| (w0 * i as f64).sin()).collect();
        let noisy: Vec<f64> = clean.iter().map(|c| c + 0.2 * (rng.gen::<f64>() * 2.0 - 1.0) * 3f64.sqrt()).collect();
        let b = decompose(&noisy, band_count(n)).unwrap();
        let out = b.reconstruct(&[0.0, 0.0]);
        let hi_before = energy_above(&noisy, PI / 4.0);
        let hi_after = energy_above(&out, PI / 4.0);
        println!("energy above pi/4: {hi_before:.1} -> {hi_after:.2} ({:.1}x less)", hi_before / hi_after);
        assert!(hi_after * 10.0 < hi_before);
        // Amplitude of the slow part: projection on the clean sinusoid, over the interior.
        let proj = |s: &[f64]| {
            let (a, b): (f64, f64) = (64..n - 64)
                .map(|i| (s[i] * clean[i], clean[i] * clean[i]))
                .fold((0.0, 0.0), |x, y| (x.0 + y.0, x.1 + y.1));
            a / b
        };
        let amp = proj(&out);
        println!("slow sinusoid amplitude after smoothing: {amp:.4}");
        assert!((amp - 1.0).abs() < 0.03);
    }

    #[test]
    fn boosted_band_on_a_reference_clip_reports_energy() {
        // Bandai walk (195 frames at 30 Hz, 8 bands): band 2 (about 2 Hz: the gait's detail) boosted
        // by 2. The report's "after" is measured on the output: for a linear filter bank every band's
        // energy grows by a factor in [1, g^2] (the response 1 + (g - 1) B_2 lies in [1, g]), band 2's
        // the most; 2% slack for the exponential map's nonlinearity. Every rotating joint is reported
        // under one representation.
        let Some((_, bvh)) = reference_bvhs().into_iter().find(|(n, _)| n.starts_with("bandai1")) else { return };
        let g = 2.0;
        let opts = BandsOptions { gains: vec![1.0, 1.0, g], bands: None, boundary: Boundary::default() };
        let (out, report) = apply(&bvh, &opts).unwrap();
        assert_ne!(out.frames, bvh.frames);
        let mut ratios = Vec::new();
        for (k, e) in report.energy.iter().enumerate() {
            println!(
                "band {k} (gain {}): rotation {:.1} -> {:.1} deg^2, position {:.2} -> {:.2} cm^2",
                e.gain, e.rotation_before, e.rotation_after, e.position_before, e.position_after
            );
            ratios.push(e.rotation_after / e.rotation_before);
        }
        assert!(ratios.iter().all(|&r| (0.98..=g * g * 1.02).contains(&r)), "{ratios:?}");
        assert!(ratios.iter().all(|&r| r <= ratios[2] + 1e-9), "{ratios:?}");
        assert!(ratios[2] > 1.5, "{ratios:?}");
        let rotating = bvh.joints.iter().filter(|j| j.channels.iter().any(|c| !c.is_position())).count();
        assert_eq!(report.euler_joints.len() + report.exp_map_joints.len(), rotating);
        assert!(report.euler_joints.is_empty(), "{:?}", report.euler_joints);
    }

    #[test]
    fn bad_gains_are_errors() {
        let s: Vec<f64> = (0..100).map(|i| (i as f64 * 0.1).sin()).collect();
        let bvh = Bvh {
            joints: vec![crate::formats::bvh::BvhJoint {
                name: "root".into(),
                parent: None,
                offset: [0.0; 3],
                channels: vec![crate::formats::bvh::Channel::Xposition, crate::formats::bvh::Channel::Zrotation],
                end_site: Some([0.0, 1.0, 0.0]),
                channel_offset: 0,
            }],
            frame_time_s: 0.01,
            frames: s.iter().map(|v| vec![*v, 10.0 * v]).collect(),
        };
        assert_eq!(apply_gains(&bvh, &[]), Err(BandsError::NoGains));
        assert!(matches!(apply_gains(&bvh, &[1.0, f64::NAN]), Err(BandsError::BadGain { index: 1, .. })));
        assert!(matches!(apply_gains(&bvh, &[f64::INFINITY]), Err(BandsError::BadGain { index: 0, .. })));
        let too_many = vec![1.0; band_count(100) + 1];
        let e = apply_gains(&bvh, &too_many).unwrap_err();
        assert!(matches!(e, BandsError::TooManyGains { given: 8, bands: 7, frames: 100 }), "{e}");
        println!("{e}");
        let mut empty = bvh.clone();
        empty.frames.clear();
        assert_eq!(apply_gains(&empty, &[1.0]), Err(BandsError::Empty));
        let mut bad = bvh.clone();
        bad.frames[3].pop();
        assert!(matches!(apply_gains(&bad, &[1.0]), Err(BandsError::BadFrame { frame: 3, .. })));
        assert!(parse_gains("").is_err());
        assert!(parse_gains("1,x").unwrap_err().contains("gain 1"));
        assert!(parse_gains("1,nan").is_err());
        assert_eq!(parse_gains(" 1, 0.5 ,2").unwrap(), vec![1.0, 0.5, 2.0]);
        // A 1-channel Zrotation joint (not three axes) is filtered as an unwrapped signal: gains
        // other than 1 change it, unit gains do not.
        let (smoothed, report) =
            apply(&bvh, &BandsOptions { gains: vec![0.0], bands: None, boundary: Boundary::default() }).unwrap();
        assert_eq!(report.euler_joints, vec!["root".to_string()]);
        assert_ne!(smoothed.frames, bvh.frames);
    }
}
