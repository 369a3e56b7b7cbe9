//! Automatic marker labelling against the simulator's truth: the static T-pose fit
//! (`label_static`) on the performer's 41 markers placed anywhere, and the [`Labeller`] through a
//! simulated take (cameras -> Reconstructor -> Tracker -> Labeller), with swaps and gaps.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::f64::consts::TAU;
use std::time::Instant;

use mocap_engine::reconstruct::{ReconstructionParams, Reconstructor};
use mocap_engine::track::label::{label_static, LabelError, LabelParams, Labeller};
use mocap_engine::track::{Tracker, TrackerParams};
use mocap_sim::performer::Performer;
use mocap_sim::{Stage, StageConfig};
use mocap_tests::{sim_template, true_markers};
use nalgebra::{Point2, Point3, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Box-Muller: one standard normal draw.
fn gauss(rng: &mut Pcg64) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

/// The sim T-pose moved anywhere on a 3 x 3 m floor, turned to a random heading, scaled 0.85..1.15,
/// 1 mm Gaussian noise per axis, 0-3 markers missing, 0-3 false points anywhere in a 2 x 2 x 2 m box
/// around the performer, shuffled: every point gets its true label (false points none), in every one of
/// 200 seeded trials. The truth is the order the points were built in.
#[test]
fn label_static_recovers_every_label_of_a_moved_scaled_noisy_t_pose() {
    let perf = Performer::new(0.007, 1.2);
    let template = sim_template(&perf);
    let params = LabelParams::default();
    let mut rng = Pcg64::seed_from_u64(4);
    let (mut worst_rms, mut worst_scale_err, mut worst_time) = (0.0f64, 0.0f64, 0.0f64);
    for trial in 0..200 {
        let scale = rng.gen_range(0.85..1.15);
        let yaw = rng.gen_range(0.0..TAU);
        let t = Vector3::new(rng.gen_range(-1.5..1.5), rng.gen_range(-1.5..1.5), 0.0);
        let (s, c) = yaw.sin_cos();
        let mut pts: Vec<(Point3<f64>, Option<usize>)> = template
            .positions_m
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let q = a * scale;
                let noise = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 0.001;
                (Point3::new(c * q.x - s * q.y, s * q.x + c * q.y, q.z) + t + noise, Some(k))
            })
            .collect();
        let missing = rng.gen_range(0..=3);
        for _ in 0..missing {
            let i = rng.gen_range(0..pts.len());
            pts.remove(i);
        }
        let false_points = rng.gen_range(0..=3);
        for _ in 0..false_points {
            let p =
                Point3::new(t.x + rng.gen_range(-1.0..1.0), t.y + rng.gen_range(-1.0..1.0), rng.gen_range(0.0..2.0));
            pts.push((p, None));
        }
        pts.shuffle(&mut rng);
        let points: Vec<Point3<f64>> = pts.iter().map(|p| p.0).collect();
        let t0 = Instant::now();
        let got = label_static(&template, &points, &params)
            .unwrap_or_else(|e| panic!("trial {trial} (scale {scale:.3}, yaw {:.1} deg): {e}", yaw.to_degrees()));
        worst_time = worst_time.max(t0.elapsed().as_secs_f64());
        for (i, (_, truth)) in pts.iter().enumerate() {
            assert_eq!(got.assignment[i], *truth, "trial {trial}: point {i}");
        }
        worst_rms = worst_rms.max(got.rms_m);
        worst_scale_err = worst_scale_err.max((got.scale - scale).abs());
    }
    println!(
        "200 trials all labelled right; worst fit RMS {:.2} mm, worst scale error {:.4}, slowest {:.2} ms",
        worst_rms * 1e3,
        worst_scale_err,
        worst_time * 1e3
    );
    // 1 mm per axis is 1.7 mm in 3D: the RMS stays near it (2.5 mm leaves room for 38 samples).
    assert!(worst_rms < 0.0025, "{worst_rms}");
    // The scale comes from ~40 points spread over 1.7 m with 1 mm noise: 0.005 is generous.
    assert!(worst_scale_err < 0.005, "{worst_scale_err}");
}

/// Refusals, each with the error that says why: walking frames (arms down, legs apart) are not a
/// T-pose; 10 points or none are too few; an inconsistent template is rejected.
#[test]
fn label_static_refuses_walking_frames_and_too_few_points() {
    let perf = Performer::new(0.007, 1.2);
    let template = sim_template(&perf);
    let params = LabelParams::default();
    for t in [0.5, 1.3, 2.9, 4.4] {
        let points = perf.marker_positions(&perf.pose(t));
        let err = label_static(&template, &points, &params).unwrap_err();
        println!("walk at {t} s: {err}");
        assert!(matches!(err, LabelError::NotATPose { .. } | LabelError::PoorFit { .. }), "{err:?}");
    }
    let tpose = perf.marker_positions(&perf.t_pose());
    let err = label_static(&template, &tpose[..10], &params).unwrap_err();
    println!("10 points: {err}");
    assert!(matches!(err, LabelError::TooFewPoints { points: 10, markers: 41, needed: 35 }), "{err:?}");
    assert!(matches!(label_static(&template, &[], &params), Err(LabelError::TooFewPoints { points: 0, .. })));
    // NaN points are ignored (and left unlabelled), the rest still labels.
    let mut with_nan = tpose.clone();
    with_nan.insert(3, Point3::new(f64::NAN, 0.0, 1.0));
    let got = label_static(&template, &with_nan, &params).unwrap();
    assert_eq!(got.assignment[3], None);
    assert_eq!(got.assignment[4], Some(3));
    let mut bad = template.clone();
    bad.segments.pop();
    assert!(matches!(label_static(&bad, &tpose, &params), Err(LabelError::InvalidTemplate(_))));
}

/// Per point of a frame, the true marker: the nearest truth marker within 1 cm.
fn true_labels(points: &[Point3<f64>], truth: &[Point3<f64>]) -> Vec<Option<usize>> {
    true_markers(points, truth, 0.01)
}

/// What one simulated take gave.
#[derive(Debug, Default)]
struct TakeResult {
    /// (marker, frame) pairs with the marker reconstructed (a point within 1 cm of it).
    reconstructed: usize,
    /// Of those, labelled with the right label.
    labelled_right: usize,
    /// Points labelled with another marker's label.
    wrong: usize,
    /// Points with no marker within 1 cm that got a label.
    ghosts_labelled: usize,
    /// Returns after a gap that retired the marker's track (more than 12 frames unseen): marker, frame
    /// it was reconstructed again, first frame it was labelled right again.
    returns: Vec<(usize, u64, Option<u64>)>,
    stats: mocap_engine::track::label::LabelStats,
    initialised_at: Option<u64>,
    mean_time_s: f64,
}

/// Run `ticks` frames of the stage through Reconstructor, Tracker and Labeller; `hide` lists
/// (marker, first tick, end tick) whose blobs are removed from every camera (an occlusion in all
/// views, as when a hand passes behind the body).
fn run_take(cfg: StageConfig, ticks: u64, hide: &[(usize, u64, u64)]) -> TakeResult {
    let stage = Stage::new(cfg).unwrap();
    let cal = stage.calibration();
    let mut recon = Reconstructor::new(cal.cameras.clone(), ReconstructionParams::default());
    let mut tracker = Tracker::new(TrackerParams::default(), 120.0);
    let template = sim_template(stage.performer());
    let m = template.len();
    let mut labeller = Labeller::new(template, LabelParams::default());
    let mut r = TakeResult::default();
    let mut last_present: Vec<Option<u64>> = vec![None; m];
    let mut ever_labelled = vec![false; m];
    let mut label_time = 0.0f64;
    for tick in 0..ticks {
        let frames: Vec<Vec<Point2<f64>>> = (0..cal.cameras.len())
            .map(|c| {
                let f = stage.render(c, tick);
                f.centroids
                    .iter()
                    .zip(&f.truth)
                    .filter(|(_, t)| !t.is_some_and(|k| hide.iter().any(|h| h.0 == k && (h.1..h.2).contains(&tick))))
                    .map(|(p, _)| Point2::new(p.x, p.y))
                    .collect()
            })
            .collect();
        let (points, _) = recon.reconstruct(&frames);
        let positions: Vec<Point3<f64>> = points.iter().map(|p| p.position).collect();
        let ids = tracker.update(tick, &positions);
        let input: Vec<(u32, Point3<f64>)> = ids.iter().copied().zip(positions.iter().copied()).collect();
        let t0 = Instant::now();
        let labels = labeller.update(tick, &input);
        label_time += t0.elapsed().as_secs_f64();
        if labeller.is_initialised() && r.initialised_at.is_none() {
            r.initialised_at = Some(tick);
            let truth = stage.performer().marker_positions(&stage.pose(stage.tick_time_s(tick)));
            for (k, (p, measured)) in labeller.subject_positions().iter().enumerate() {
                let e = (p - truth[k]).norm();
                if !measured || e > 0.005 {
                    println!(
                        "initial {}: measured {measured}, {:.1} mm from truth",
                        labeller.template().names[k],
                        e * 1e3
                    );
                }
            }
        }
        let truth = stage.performer().marker_positions(&stage.pose(stage.tick_time_s(tick)));
        let truth_labels = true_labels(&positions, &truth);
        let mut present = vec![false; m];
        let mut right = vec![false; m];
        for (i, (&label, &tl)) in labels.iter().zip(&truth_labels).enumerate() {
            if let Some(k) = tl {
                present[k] = true;
            }
            match (label, tl) {
                (Some(l), Some(k)) if l == k => right[k] = true,
                (Some(l), Some(k)) => {
                    r.wrong += 1;
                    println!("tick {tick}: point {i} (track {}) labelled {l} but is marker {k}", ids[i]);
                }
                (Some(l), None) => {
                    r.ghosts_labelled += 1;
                    println!(
                        "tick {tick}: point {i} (track {}, no marker within 1 cm) labelled {l}, {:.1} mm from it",
                        ids[i],
                        (positions[i] - truth[l]).norm() * 1e3
                    );
                }
                (None, _) => {}
            }
        }
        for k in 0..m {
            if present[k] {
                r.reconstructed += 1;
                r.labelled_right += usize::from(right[k]);
                if let Some(last) = last_present[k] {
                    if tick - last > 13 && ever_labelled[k] {
                        r.returns.push((k, tick, None));
                    }
                }
                last_present[k] = Some(tick);
            }
            if right[k] {
                ever_labelled[k] = true;
                for ret in r.returns.iter_mut().filter(|ret| ret.0 == k && ret.2.is_none()) {
                    ret.2 = Some(tick);
                }
            }
        }
    }
    r.stats = labeller.stats();
    r.mean_time_s = label_time / ticks as f64;
    let names = &labeller.template().names;
    println!(
        "{ticks} frames: {}/{} reconstructed markers labelled ({:.2} %), {} wrong labels, {} ghost points labelled; \
         initialised at {:?}; labeller {:.1} us per frame",
        r.labelled_right,
        r.reconstructed,
        100.0 * r.labelled_right as f64 / r.reconstructed.max(1) as f64,
        r.wrong,
        r.ghosts_labelled,
        r.initialised_at,
        r.mean_time_s * 1e6
    );
    println!("stats: {:?}", r.stats);
    for (k, back, at) in &r.returns {
        println!("  {} back at tick {back} after a long gap, labelled again at {at:?}", names[*k]);
    }
    r
}

fn marker(name: &str) -> usize {
    mocap_sim::performer::MARKER_ORDER.iter().position(|n| *n == name).unwrap()
}

/// The whole chain on the simulated stage: a walk that starts with a 1 s T-pose (8 cameras, default
/// 0.3 px noise and 0.5 reflections per camera frame), 6 s at 120 Hz, reconstructed (Reconstructor),
/// tracked (Tracker), labelled (Labeller); each labelled point compared with the truth markers (the
/// nearest true marker within 1 cm is its true label). Eight cameras see every marker in every frame
/// of this walk, so occlusions are made: eight markers (on segments with 1, 2, 3 and 5 markers, and
/// a whole foot at once) lose their blobs in every camera for 20-45 frames, longer than the tracker's
/// 12-frame gap, so each comes back on a new track.
///
/// Asserted: initialised on the first frame (the T-pose); zero wrong labels and zero labelled ghosts in
/// any frame; at least 99 % of the reconstructed true markers labelled over the take (the misses: the
/// frames between a return and its re-labelling); every one of the 8 returns re-labelled within 3
/// frames of coming back.
#[test]
fn stage_walk_is_labelled_through_occlusions() {
    let cfg = StageConfig { t_pose_s: 1.0, ..StageConfig::default() };
    let hide = [
        (marker("LWRA"), 300, 340),
        (marker("RFIN"), 330, 360),
        (marker("LKNE"), 380, 410),
        (marker("RSHO"), 420, 465),
        (marker("T10"), 450, 480),
        (marker("LHEE"), 520, 545),
        (marker("LTOE"), 520, 545),
        (marker("LMT5"), 520, 545),
    ];
    let r = run_take(cfg, 720, &hide);
    assert_eq!(r.initialised_at, Some(0), "the first frame is a T-pose and labels");
    assert_eq!(r.wrong, 0);
    assert_eq!(r.ghosts_labelled, 0);
    let fraction = r.labelled_right as f64 / r.reconstructed as f64;
    assert!(fraction >= 0.99, "{fraction}");
    assert_eq!(r.returns.len(), hide.len(), "{:?}", r.returns);
    for (k, back, at) in &r.returns {
        assert!(at.is_some_and(|a| a <= back + 3), "marker {k} back at {back}, labelled again at {at:?}");
    }
}

/// Four cameras instead of eight: real occlusions (the body hides markers from half the ring) and
/// markers seen by only two cameras, whose reconstructions can be biased or replaced by ghost points
/// (wrong correspondences) near the marker. Asserted: initialised during the T-pose; zero points
/// carrying another marker's label. Honest bound: the tracker sometimes continues a marker's track on
/// such a biased point 1.3-5 cm from the marker, which then carries the right marker's label but is
/// more than the 1 cm truth radius away (counted as `ghosts_labelled`; measured 79 of ~24 000 labels,
/// 0.33 %); at most 0.5 % is allowed. At least 80 % of the reconstructed markers labelled (measured
/// 86 %: the rest are markers re-appearing where no rigid prediction reaches, e.g. a wrist marker
/// whose forearm mates are hidden too).
#[test]
fn stage_walk_with_four_cameras() {
    let cfg = StageConfig { t_pose_s: 1.0, cameras: 4, ..StageConfig::default() };
    let r = run_take(cfg, 720, &[]);
    assert!(r.initialised_at.is_some_and(|t| t < 120), "labels during the T-pose");
    assert_eq!(r.wrong, 0);
    assert!((r.ghosts_labelled as f64) <= 0.005 * r.labelled_right as f64, "{}", r.ghosts_labelled);
    let fraction = r.labelled_right as f64 / r.reconstructed as f64;
    assert!(fraction >= 0.80, "{fraction}");
}
