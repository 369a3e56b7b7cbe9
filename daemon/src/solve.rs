//! `mocap solve`: a skeleton fitted to a take's markers, written as BVH (and ASF/AMC).
//!
//! ```text
//! take folder (unlabelled tracks) --Labeller (marker-set template, from the take's starting T-pose)--+
//! labelled C3D --------------------------------------------------------------------------------------+
//!   -> labelled frames (marker-set order, metres, Z up)
//!   -> static frames (--static trial, or the take's own starting T-pose) [+ --rom trial]
//!   -> calibrate_subject (bone lengths, marker offsets)  -> solve_sequence (IK per frame, contacts,
//!      foot locking)  -> BVH (Y up, cm) / ASF+AMC, report (--json, --report)
//! ```
//!
//! Beside the solve it measures the naive result the issue asks for: every joint placed straight on
//! its marker (the marker set's `naive_marker`), with its bone-length variation and foot slide.

use std::path::{Path, PathBuf};
use std::time::Instant;

use mocap_engine::formats::acclaim_bvh::bvh_to_asf_amc;
use mocap_engine::formats::asf_amc::{write_amc, write_asf};
use mocap_engine::formats::c3d::{read_c3d, write_c3d, C3dFile, C3dValue, PointSample};
use mocap_engine::skeleton::centres::Measurements;
use mocap_engine::skeleton::export::to_bvh;
use mocap_engine::skeleton::foot::{solve_sequence, SequenceOptions, SequenceResult};
use mocap_engine::skeleton::markerset::MarkerSet;
use mocap_engine::skeleton::subject::calibrate_subject;
use mocap_engine::skeleton::Subject;
use mocap_engine::track::label::{LabelParams, LabelTemplate, Labeller};
use nalgebra::{Point3, Vector3};
use serde::Serialize;

use crate::motion_io::{write_atomically, write_motion};

/// Arguments of `mocap solve`.
#[derive(Debug, Clone, clap::Args)]
pub struct SolveArgs {
    /// A take folder (its reconstructed, unlabelled tracks are labelled from the T-pose the take
    /// starts with) or a labelled C3D file (labels as the marker set's; `Subject:LASI` counts as LASI).
    pub input: PathBuf,
    /// The marker set: a marker-set TOML file, or a built-in set's name (mocapd-sim-41,
    /// plug-in-gait-39, seed-14, plug-in-gait-lower-16).
    #[arg(long, value_name = "FILE|NAME")]
    pub markerset: String,
    /// Where to write the solved skeleton motion (BVH, Y up, centimetres).
    #[arg(long, value_name = "OUT.bvh")]
    pub bvh: PathBuf,
    /// Also write the skeleton as an Acclaim ASF file.
    #[arg(long, value_name = "OUT.asf")]
    pub asf: Option<PathBuf>,
    /// Also write the motion as an Acclaim AMC file (its skeleton goes to --asf, or beside it).
    #[arg(long, value_name = "OUT.amc")]
    pub amc: Option<PathBuf>,
    /// Static trial (take folder or labelled C3D) to calibrate the subject from; without it, the
    /// still frames at the start of the input (a T-pose held still). A walk recorded without a static
    /// trial and without still frames (many gait-lab files start mid-stride) can name itself: every
    /// frame is then averaged in the body frame, so the bones are those of the walk's mean pose
    /// (slightly short where a joint swings far about it).
    #[arg(long = "static", value_name = "TAKE|FILE.c3d")]
    pub static_trial: Option<PathBuf>,
    /// Range-of-motion trial (take folder or labelled C3D) for the functional joint centres.
    #[arg(long, value_name = "TAKE|FILE.c3d")]
    pub rom: Option<PathBuf>,
    /// Subject measurements (TOML table of metres: knee-width = 0.105, ...); default: the marker
    /// set's own.
    #[arg(long, value_name = "FILE.toml")]
    pub measurements: Option<PathBuf>,
    /// Do not pin the feet during contacts (the plain per-frame IK).
    #[arg(long)]
    pub no_foot_lock: bool,
    /// Also write the labelled markers as C3D (Intel, float, mm).
    #[arg(long, value_name = "OUT.c3d")]
    pub c3d: Option<PathBuf>,
    /// Write the report as JSON to this file.
    #[arg(long, value_name = "FILE.json")]
    pub report: Option<PathBuf>,
    /// Print the report as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Labelled marker frames of one trial.
#[derive(Debug, Clone)]
pub struct Trial {
    /// `frames[f][m]`: marker m of the set in frame f, world metres, Z up; `None` when unseen.
    pub frames: Vec<Vec<Option<Point3<f64>>>>,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// For a take: the genlock tick of each frame (frame f is tick `first_tick + f`).
    pub first_tick: Option<u64>,
    /// What labelling did (takes only).
    pub labelling: Option<LabellingReport>,
}

/// What the labeller did on a take.
#[derive(Debug, Clone, Serialize)]
pub struct LabellingReport {
    /// Frame at which the labeller found the T-pose and labelled it.
    pub initialised_at_frame: Option<usize>,
    /// Tracks re-labelled after gaps.
    pub relabels: u64,
    /// Swapped labels fixed.
    pub swaps_fixed: u64,
    /// Points left without a label (reflections, unidentified), summed over frames.
    pub unlabelled_points: u64,
}

/// Statistics of a per-frame quantity.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Stats {
    /// Mean.
    pub mean: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest.
    pub max: f64,
}

/// Bone-length constancy and foot slide of one way of placing joints.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct JointQuality {
    /// Largest range (max - min over frames) of any bone's length, mm.
    pub bone_length_range_mm_max: f64,
    /// Largest coefficient of variation (std / mean) of any bone's length, %.
    pub bone_length_cv_pct_max: f64,
    /// Largest distance of a foot joint from its mean position during a contact, mm.
    pub foot_slide_mm_max: f64,
    /// Frames with a joint under the floor (z < -1 mm).
    pub frames_below_floor: usize,
    /// Bones measured.
    pub bones: usize,
}

/// One foot contact of the solve: `joint` still on the floor over frames `start..end`.
#[derive(Debug, Clone, Serialize)]
pub struct ContactInterval {
    /// The foot joint's name.
    pub joint: String,
    /// First frame.
    pub start: usize,
    /// One past the last frame.
    pub end: usize,
}

/// The report of `mocap solve` (`--json`, `--report`).
#[derive(Debug, Clone, Serialize)]
pub struct SolveReport {
    /// The input.
    pub input: String,
    /// Marker set name.
    pub markerset: String,
    /// Frames solved.
    pub frames: usize,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// For a take: the genlock tick of the first frame (frame f of the BVH is tick `first_tick + f`).
    pub first_tick: Option<u64>,
    /// Fraction of (frame, marker) slots with a labelled marker.
    pub labelled_fraction: f64,
    /// Labelling (takes only).
    pub labelling: Option<LabellingReport>,
    /// Where the subject was calibrated from.
    pub static_source: String,
    /// Static frames used.
    pub static_frames: usize,
    /// The subject's bone lengths, m, by joint.
    pub bone_lengths_m: Vec<(String, f64)>,
    /// RMS marker residual of the subject calibration, mm.
    pub calibration_residual_mm: f64,
    /// What calibration noted (methods, joints it could not place).
    pub calibration_notes: Vec<String>,
    /// Per-frame RMS marker fit of the solve, mm.
    pub marker_rms_mm: Stats,
    /// Foot contacts found.
    pub contacts: usize,
    /// The foot contacts found, by joint, in frames of the input.
    pub contact_intervals: Vec<ContactInterval>,
    /// The solved skeleton.
    pub solved: JointQuality,
    /// Joints placed straight on their markers.
    pub naive: Option<JointQuality>,
    /// Files written.
    pub outputs: Vec<String>,
    /// Wall time, s.
    pub seconds: f64,
}

/// Read the marker set: a file when `arg` names one, else a built-in set.
pub fn load_markerset(arg: &str) -> Result<MarkerSet, String> {
    let path = Path::new(arg);
    if path.exists() {
        let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read marker set {arg}: {e}"))?;
        return MarkerSet::parse(&text).map_err(|e| format!("marker set {arg}: {e}"));
    }
    MarkerSet::builtin(arg).ok_or_else(|| {
        format!(
            "marker set `{arg}` is neither a file nor a built-in set (built-in: {})",
            MarkerSet::builtin_names().join(", ")
        )
    })
}

/// The labeller's template of a marker set.
pub fn label_template(set: &MarkerSet) -> LabelTemplate {
    LabelTemplate {
        names: set.markers.iter().map(|m| m.name.clone()).collect(),
        segments: set.markers.iter().map(|m| set.joint_index(&m.segment).unwrap_or(usize::MAX)).collect(),
        positions_m: set.markers.iter().map(|m| Vector3::from(m.template_m)).collect(),
    }
}

/// Read a trial: a take folder (labelled here) or a labelled C3D file.
pub fn read_trial(path: &Path, set: &MarkerSet) -> Result<Trial, String> {
    if path.is_dir() {
        read_take_trial(path, set)
    } else {
        read_c3d_trial(path, set)
    }
}

fn read_take_trial(dir: &Path, set: &MarkerSet) -> Result<Trial, String> {
    let take = crate::take::TakeContents::read(dir).map_err(|e| e.to_string())?;
    if let Some(why) = &take.truncated {
        eprintln!("mocap: warning: {}: {why}; solving what was recorded", dir.display());
    }
    let mut frames: Vec<&crate::take::Frame3D> = take.frames.iter().collect();
    frames.sort_by_key(|f| f.tick);
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        return Err(format!(
            "take {} holds no reconstructed frames (was it recorded with mocapd run --record?)",
            dir.display()
        ));
    };
    let (t0, t1) = (first.tick, last.tick);
    let count = usize::try_from(t1 - t0 + 1).map_err(|_| "the take spans too many ticks".to_string())?;
    let mut labeller = Labeller::new(label_template(set), LabelParams::default());
    let attempt_every = ((take.meta.frame_rate_hz / 10.0).round() as u64).max(1);
    let mut out = vec![vec![None; set.markers.len()]; count];
    let mut initialised_at = None;
    let mut by_tick = frames.iter().peekable();
    for (f, row) in out.iter_mut().enumerate() {
        let tick = t0 + f as u64;
        let mut points: Vec<(u32, Point3<f64>)> = Vec::new();
        while let Some(fr) = by_tick.peek() {
            if fr.tick > tick {
                break;
            }
            if fr.tick == tick {
                points.extend(fr.points.iter().map(|p| (p.track, Point3::from(p.position_m))));
            }
            by_tick.next();
        }
        // Until labelled, a T-pose fit (5-14 ms a try) every tenth of a second, not every frame: a take
        // with no T-pose then fails in seconds, not minutes.
        if !labeller.is_initialised() && tick % attempt_every != 0 {
            continue;
        }
        let labels = labeller.update(tick, &points);
        if initialised_at.is_none() && labeller.is_initialised() {
            initialised_at = Some(f);
        }
        for ((_, p), label) in points.iter().zip(labels) {
            if let Some(slot) = label.and_then(|m| row.get_mut(m)) {
                *slot = Some(*p);
            }
        }
    }
    if initialised_at.is_none() {
        let why = labeller.error().map(|e| format!(": {e}")).unwrap_or_default();
        return Err(format!(
            "{}: no frame of the take could be labelled as a T-pose of marker set {}{why}; start takes \
             in a T-pose (the simulator: [sim] t-pose-s = 1), or solve a labelled C3D",
            dir.display(),
            set.name
        ));
    }
    let stats = labeller.stats();
    Ok(Trial {
        frames: out,
        rate_hz: take.meta.frame_rate_hz,
        first_tick: Some(t0),
        labelling: Some(LabellingReport {
            initialised_at_frame: initialised_at,
            relabels: stats.relabels,
            swaps_fixed: stats.swaps_fixed,
            unlabelled_points: stats.unlabelled_points,
        }),
    })
}

/// The up axis of a C3D file from `POINT:Y_SCREEN` (`+Z` when absent: Vicon's and Qualisys's habit).
fn c3d_up_axis(file: &C3dFile) -> String {
    file.groups
        .iter()
        .filter(|g| g.name.eq_ignore_ascii_case("POINT"))
        .flat_map(|g| g.parameters.iter())
        .find(|p| p.name.eq_ignore_ascii_case("Y_SCREEN"))
        .and_then(|p| match &p.value {
            C3dValue::Char(bytes) => Some(String::from_utf8_lossy(bytes).trim().to_ascii_uppercase()),
            _ => None,
        })
        .unwrap_or_else(|| "+Z".to_string())
}

fn read_c3d_trial(path: &Path, set: &MarkerSet) -> Result<Trial, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let file = read_c3d(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let scale = file
        .metres_per_unit()
        .ok_or_else(|| format!("{}: POINT:UNITS `{}` is not mm, cm or m", path.display(), file.point_units.trim()))?;
    // To Z up: a Y-up file is turned +90 degrees about x, (x, y, z) -> (x, -z, y).
    let y_up = c3d_up_axis(&file) == "+Y";
    // Per marker of the set, the file's point that carries it.
    let source = set.match_labels(&file.point_labels);
    let found = source.iter().flatten().count();
    if found < 3 {
        return Err(format!(
            "{}: only {found} of its {} point labels are markers of set {} (labels: {}); is it the \
             right marker set?",
            path.display(),
            file.point_labels.len(),
            set.name,
            file.point_labels.iter().take(12).cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    let frames = file
        .frames
        .iter()
        .map(|row| {
            source
                .iter()
                .map(|col| {
                    let s = (*col).and_then(|c| row.get(c)).copied().flatten()?;
                    let [x, y, z] = s.xyz.map(|v| f64::from(v) * scale);
                    let p = if y_up { Point3::new(x, -z, y) } else { Point3::new(x, y, z) };
                    p.coords.iter().all(|v| v.is_finite()).then_some(p)
                })
                .collect()
        })
        .collect();
    let rate_hz = f64::from(file.point_rate_hz);
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(format!("{}: POINT:RATE {rate_hz} is not a frame rate", path.display()));
    }
    Ok(Trial { frames, rate_hz, first_tick: None, labelling: None })
}

/// Labelled markers a static frame needs: four fifths of the set's, at least 3.
pub fn static_markers_needed(markers: usize) -> usize {
    (markers * 4).div_ceil(5).max(3)
}

/// Whether `frame` is still against `first`: at least `needed` markers seen in both, their median
/// displacement under 5 mm and none over 20 mm (a performer holding a T-pose sways a few mm, and
/// frame-to-frame noise rules out a speed test).
pub fn still_since(first: &[Option<Point3<f64>>], frame: &[Option<Point3<f64>>], needed: usize) -> bool {
    let mut moved: Vec<f64> =
        first.iter().zip(frame).filter_map(|(a, b)| Some((b.as_ref()? - a.as_ref()?).norm())).collect();
    if moved.len() < needed {
        return false;
    }
    moved.sort_by(f64::total_cmp);
    moved[moved.len() / 2] <= 0.005 && moved.last().is_none_or(|&m| m <= 0.02)
}

/// The static frames at the start of a trial: from the first frame with most markers labelled, while
/// the markers stay still against it ([`still_since`]), at most 2 s.
pub fn leading_static_frames(trial: &Trial) -> Vec<Vec<Option<Point3<f64>>>> {
    let needed = static_markers_needed(trial.frames.first().map_or(0, Vec::len));
    let Some(start) = trial.frames.iter().position(|f| f.iter().flatten().count() >= needed) else {
        return Vec::new();
    };
    let first = &trial.frames[start];
    let max_frames = (2.0 * trial.rate_hz).round() as usize;
    trial.frames[start..].iter().take(max_frames).take_while(|f| still_since(first, f, needed)).cloned().collect()
}

fn stats(values: &[f64]) -> Stats {
    if values.is_empty() {
        return Stats::default();
    }
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let Some(&max) = sorted.last() else { return Stats::default() };
    let p95 = sorted[((sorted.len() - 1) as f64 * 0.95).round() as usize];
    Stats { mean: sorted.iter().sum::<f64>() / sorted.len() as f64, p95, max }
}

/// Bone-length constancy, foot slide during `contacts` and floor of joint trajectories
/// (`joints[f][j]`, None where unknown); `parents[j]` is the joint's parent.
pub fn joint_quality(
    joints: &[Vec<Option<Point3<f64>>>],
    parents: &[Option<usize>],
    contacts: &[(usize, usize, usize)],
) -> JointQuality {
    let mut q = JointQuality::default();
    for (j, parent) in parents.iter().enumerate() {
        let Some(p) = *parent else { continue };
        let lengths: Vec<f64> = joints
            .iter()
            .filter_map(|f| Some((f.get(j).copied().flatten()? - f.get(p).copied().flatten()?).norm()))
            .collect();
        if lengths.len() < 2 {
            continue;
        }
        q.bones += 1;
        let (lo, hi) = lengths.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &l| (a.min(l), b.max(l)));
        let mean = lengths.iter().sum::<f64>() / lengths.len() as f64;
        let var = lengths.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lengths.len() as f64;
        q.bone_length_range_mm_max = q.bone_length_range_mm_max.max((hi - lo) * 1e3);
        if mean > 0.0 {
            q.bone_length_cv_pct_max = q.bone_length_cv_pct_max.max(100.0 * var.sqrt() / mean);
        }
    }
    for &(joint, start, end) in contacts {
        let pts: Vec<Point3<f64>> = joints
            .get(start..end.min(joints.len()))
            .unwrap_or(&[])
            .iter()
            .filter_map(|f| f.get(joint).copied().flatten())
            .collect();
        if pts.is_empty() {
            continue;
        }
        let mean = pts.iter().fold(Vector3::zeros(), |acc, p| acc + p.coords) / pts.len() as f64;
        let slide = pts.iter().map(|p| (p.coords - mean).norm()).fold(0.0, f64::max);
        q.foot_slide_mm_max = q.foot_slide_mm_max.max(slide * 1e3);
    }
    q.frames_below_floor = joints.iter().filter(|f| f.iter().flatten().any(|p| p.z < -1e-3)).count();
    q
}

/// The naive joints: each joint straight on its marker (the set's `naive_marker`), None without one.
pub fn naive_joints(set: &MarkerSet, frames: &[Vec<Option<Point3<f64>>>]) -> Vec<Vec<Option<Point3<f64>>>> {
    let column: Vec<Option<usize>> =
        set.joints.iter().map(|j| j.naive_marker.as_deref().and_then(|m| set.marker_index(m))).collect();
    frames.iter().map(|f| column.iter().map(|c| c.and_then(|m| f.get(m).copied().flatten())).collect()).collect()
}

/// Everything `mocap solve` computes, before writing.
pub struct Solution {
    /// The marker set solved with (the given one, less markers the input never shows, see [`solve`]).
    pub set: MarkerSet,
    /// The calibrated subject.
    pub subject: Subject,
    /// The solve.
    pub result: SequenceResult,
    /// The labelled input.
    pub trial: Trial,
    /// The report (outputs and seconds filled by [`run`]).
    pub report: SolveReport,
}

fn read_measurements(path: &Path) -> Result<Measurements, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    Measurements::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
}

/// Label, calibrate and solve (no files written).
pub fn solve(args: &SolveArgs, set: &MarkerSet) -> Result<Solution, String> {
    let progress_read = Instant::now();
    let trial = read_trial(&args.input, set)?;
    if trial.frames.is_empty() {
        return Err(format!("{}: no frames to solve", args.input.display()));
    }
    let (static_frames, static_source) = match &args.static_trial {
        Some(p) => (read_trial(p, set)?.frames, p.display().to_string()),
        None => (leading_static_frames(&trial), "the T-pose at the start of the input".to_string()),
    };
    if static_frames.len() < 5 {
        return Err(format!(
            "{}: found {} static frames at its start to calibrate the subject from (at least 5 needed): \
             give a static trial with --static, or start the take in a T-pose held still",
            args.input.display(),
            static_frames.len()
        ));
    }
    let rom_frames = match &args.rom {
        Some(p) => read_trial(p, set)?.frames,
        None => Vec::new(),
    };
    // The operator's measurements over the marker set's defaults.
    let measurements = match &args.measurements {
        Some(p) => read_measurements(p)?,
        None => Measurements::default(),
    }
    .over_defaults(set);
    if progress_read.elapsed().as_secs_f64() > 1.0 {
        eprintln!("mocap: read and labelled in {:.1} s", progress_read.elapsed().as_secs_f64());
    }
    // Markers no static frame shows (a lower-body walk without heel markers) leave the set when no
    // joint's method reads them, so the subject can still be calibrated from the rest.
    let unseen: Vec<usize> = (0..set.markers.len())
        .filter(|&m| static_frames.iter().all(|f| f.get(m).is_none_or(Option::is_none)))
        .collect();
    let reduced = if unseen.is_empty() { None } else { set.without_markers(&unseen) };
    let dropped_note = reduced.as_ref().map(|_| {
        let names: Vec<&str> = unseen.iter().filter_map(|&m| set.markers.get(m)).map(|m| m.name.as_str()).collect();
        format!("markers no static frame shows, left out of the set: {}", names.join(", "))
    });
    let (set, trial, static_frames, rom_frames) = match reduced {
        Some(reduced) => {
            let keep = |frames: Vec<Vec<Option<Point3<f64>>>>| -> Vec<Vec<Option<Point3<f64>>>> {
                frames
                    .into_iter()
                    .map(|f| f.into_iter().enumerate().filter(|(m, _)| !unseen.contains(m)).map(|(_, p)| p).collect())
                    .collect()
            };
            let trial = Trial { frames: keep(trial.frames), ..trial };
            (reduced, trial, keep(static_frames), keep(rom_frames))
        }
        None => (set.clone(), trial, static_frames, rom_frames),
    };
    let set = &set;
    let (subject, mut calibration) = calibrate_subject(set, &measurements, &static_frames, &rom_frames)
        .map_err(|e| format!("subject calibration: {e}"))?;
    calibration.notes.extend(dropped_note);
    let options = SequenceOptions { lock_feet: !args.no_foot_lock, ..SequenceOptions::for_subject(&subject) };
    let mut progress = crate::edit::progress_line("solving");
    let result = solve_sequence(&subject, &trial.frames, trial.rate_hz, &options, &mut progress)
        .map_err(|e| format!("solve: {e}"))?;

    let parents: Vec<Option<usize>> = subject.skeleton.joints.iter().map(|j| j.parent).collect();
    let contacts: Vec<(usize, usize, usize)> = result.contacts.iter().map(|c| (c.joint, c.start, c.end)).collect();
    let solved_joints: Vec<Vec<Option<Point3<f64>>>> =
        result.poses.iter().map(|p| subject.skeleton.joint_positions(p).into_iter().map(Some).collect()).collect();
    let solved = joint_quality(&solved_joints, &parents, &contacts);
    let naive_j = naive_joints(set, &trial.frames);
    // The naive bones: between joints that both have a naive marker, along the skeleton (the nearest
    // ancestor that has one).
    let naive_parents: Vec<Option<usize>> = (0..parents.len())
        .map(|j| {
            let has = |k: usize| set.joints.get(k).is_some_and(|s| s.naive_marker.is_some());
            if !has(j) {
                return None;
            }
            let mut p = parents[j];
            while let Some(k) = p {
                if has(k) {
                    return Some(k);
                }
                p = parents[k];
            }
            None
        })
        .collect();
    let naive_q = joint_quality(&naive_j, &naive_parents, &contacts);
    let slots = trial.frames.len() * set.markers.len();
    let labelled = trial.frames.iter().map(|f| f.iter().flatten().count()).sum::<usize>();
    let report = SolveReport {
        input: args.input.display().to_string(),
        markerset: set.name.clone(),
        frames: trial.frames.len(),
        rate_hz: trial.rate_hz,
        first_tick: trial.first_tick,
        labelled_fraction: if slots > 0 { labelled as f64 / slots as f64 } else { 0.0 },
        labelling: trial.labelling.clone(),
        static_source,
        static_frames: static_frames.len(),
        bone_lengths_m: calibration.bone_lengths_m.clone(),
        calibration_residual_mm: calibration.marker_residual_m * 1e3,
        calibration_notes: calibration.notes.clone(),
        marker_rms_mm: stats(&result.rms_m.iter().map(|r| r * 1e3).collect::<Vec<_>>()),
        contacts: result.contacts.len(),
        contact_intervals: result
            .contacts
            .iter()
            .map(|c| ContactInterval {
                joint: subject.skeleton.joints.get(c.joint).map_or_else(String::new, |j| j.name.clone()),
                start: c.start,
                end: c.end,
            })
            .collect(),
        solved,
        naive: (naive_q.bones > 0).then_some(naive_q),
        outputs: Vec::new(),
        seconds: 0.0,
    };
    Ok(Solution { set: set.clone(), subject, result, trial, report })
}

/// The labelled markers as C3D (Intel, float, mm).
fn trial_c3d(set: &MarkerSet, trial: &Trial) -> C3dFile {
    let frames = trial
        .frames
        .iter()
        .map(|f| {
            f.iter()
                .map(|p| {
                    p.map(|p| PointSample {
                        xyz: [(p.x * 1e3) as f32, (p.y * 1e3) as f32, (p.z * 1e3) as f32],
                        residual: 0.0,
                        camera_mask: 0,
                    })
                })
                .collect()
        })
        .collect();
    C3dFile {
        point_labels: set.markers.iter().map(|m| m.name.clone()).collect(),
        point_descriptions: set.markers.iter().map(|m| format!("on {}", m.segment)).collect(),
        point_rate_hz: trial.rate_hz as f32,
        point_units: "mm".into(),
        first_frame: 1,
        frames,
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
        ..C3dFile::default()
    }
}

fn write_outputs(args: &SolveArgs, set: &MarkerSet, solution: &Solution) -> Result<Vec<String>, String> {
    let (bvh, _) = to_bvh(&solution.subject.skeleton, &solution.result.poses, solution.trial.rate_hz)
        .map_err(|e| format!("cannot build the BVH: {e}"))?;
    let mut written: Vec<String> =
        write_motion(&args.bvh, &bvh)?.into_iter().map(|p| p.display().to_string()).collect();
    // --amc alone puts its skeleton beside it.
    let asf_path = args.asf.clone().or_else(|| args.amc.as_ref().map(|a| a.with_extension("asf")));
    if let Some(asf_path) = asf_path {
        let stem = args
            .amc
            .as_ref()
            .unwrap_or(&asf_path)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "mocapd".into());
        let (asf, amc) = bvh_to_asf_amc(&bvh, &stem).map_err(|e| format!("cannot convert to ASF/AMC: {e}"))?;
        let mut bytes = Vec::new();
        write_asf(&mut bytes, &asf).map_err(|e| format!("cannot encode ASF: {e}"))?;
        write_atomically(&asf_path, &bytes)?;
        written.push(asf_path.display().to_string());
        if let Some(amc_path) = &args.amc {
            let mut bytes = Vec::new();
            write_amc(&mut bytes, &amc).map_err(|e| format!("cannot encode AMC: {e}"))?;
            write_atomically(amc_path, &bytes)?;
            written.push(amc_path.display().to_string());
        }
    }
    if let Some(path) = &args.c3d {
        let mut bytes = Vec::new();
        write_c3d(&mut bytes, &trial_c3d(set, &solution.trial)).map_err(|e| format!("cannot encode C3D: {e}"))?;
        write_atomically(path, &bytes)?;
        written.push(path.display().to_string());
    }
    Ok(written)
}

/// Human-readable report.
pub fn describe(r: &SolveReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "solved {} frames at {} Hz with marker set {} ({:.1} % of marker slots labelled)\n",
        r.frames,
        r.rate_hz,
        r.markerset,
        100.0 * r.labelled_fraction
    ));
    if let Some(l) = &r.labelling {
        s.push_str(&format!(
            "labelling: T-pose found at frame {}, {} re-labels, {} swaps fixed, {} unlabelled points\n",
            l.initialised_at_frame.map_or("-".to_string(), |f| f.to_string()),
            l.relabels,
            l.swaps_fixed,
            l.unlabelled_points
        ));
    }
    s.push_str(&format!(
        "subject from {} ({} frames), calibration residual {:.2} mm\n",
        r.static_source, r.static_frames, r.calibration_residual_mm
    ));
    for n in &r.calibration_notes {
        s.push_str(&format!("  note: {n}\n"));
    }
    s.push_str(&format!(
        "marker fit RMS: mean {:.2} mm, p95 {:.2} mm, max {:.2} mm; {} foot contacts\n",
        r.marker_rms_mm.mean, r.marker_rms_mm.p95, r.marker_rms_mm.max, r.contacts
    ));
    let row = |name: &str, q: &JointQuality| {
        format!(
            "{name:>7}: bone length range max {:.3} mm (CV {:.3} %), foot slide max {:.2} mm, {} frames under the floor\n",
            q.bone_length_range_mm_max, q.bone_length_cv_pct_max, q.foot_slide_mm_max, q.frames_below_floor
        )
    };
    s.push_str(&row("solved", &r.solved));
    if let Some(n) = &r.naive {
        s.push_str(&row("naive", n));
    }
    for o in &r.outputs {
        s.push_str(&format!("wrote {o}\n"));
    }
    s
}

/// `mocap solve`: exit 0, or 1 with one line `mocap: error: ...`.
pub fn run(args: SolveArgs) -> std::process::ExitCode {
    match run_inner(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mocap: error: {e}");
            std::process::ExitCode::from(1)
        }
    }
}

fn run_inner(args: SolveArgs) -> Result<(), String> {
    let start = Instant::now();
    let set = load_markerset(&args.markerset)?;
    let solution = solve(&args, &set)?;
    let outputs = write_outputs(&args, &solution.set, &solution)?;
    let mut report = solution.report;
    report.outputs = outputs;
    report.seconds = start.elapsed().as_secs_f64();
    let json = serde_json::to_string_pretty(&report).map_err(|e| format!("cannot encode the report: {e}"))?;
    if let Some(path) = &args.report {
        write_atomically(path, json.as_bytes())?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", describe(&report));
    }
    Ok(())
}
