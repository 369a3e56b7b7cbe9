//! Active markers end to end (issue 4, item 6): the simulated stage with `[sim.active-markers]` on
//! (every marker blinks its code; in its off frames it emits no blob) through the real daemon
//! (`mocapd run --duration N --record`, `[active-markers]` on), and the labels recorded in the take's
//! frames checked against the simulator's truth.
//!
//! Truth per labelled point: the nearest truth marker at that tick (the stage is a pure function of
//! its configuration, so the test rebuilds it and asks [`Stage::truth`]). A **label error** is a
//! labelled point whose nearest truth marker is not the marker its label names (whatever the
//! distance). The acceptance of issue 4: 0 label errors. Reported besides: the fraction of
//! (marker, frame) pairs with the marker seen by 2+ cameras (so reconstructable) whose point carries
//! its label, counted from the time every marker has been decoded once, and the time to the first
//! decode and to every marker decoded. The take's C3D export (`mocap export`) names the decoded
//! markers' trajectories by marker, checked the same way.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::process::Command;

use mocap_engine::track::active::{CodeBook, CodeBookParams};
use mocap_sim::Stage;
use mocap_tests::{nearest_marker, python_script, record_take, reference_python};
use mocapd::config::Config;
use mocapd::take::TakeContents;
use nalgebra::Point3;

/// Both tests run the 8-camera stage in real time; two at once on a 2-core machine would hold camera
/// threads back (late samples are dropped frame sets, which is not what this test measures).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// What one run measured.
#[derive(Debug, Default)]
struct Outcome {
    frames: usize,
    labelled_points: usize,
    label_errors: usize,
    /// Labelled points more than 1 cm from every truth marker (their nearest is still their
    /// marker: points biased by a merged blob), and the largest such distance, m.
    far: usize,
    far_max_m: f64,
    first_decode_s: Option<f64>,
    all_decoded_s: Option<f64>,
    /// After every marker was decoded once: (marker, frame) pairs seen by 2+ cameras, and of those
    /// the ones whose point carried the marker's label.
    seen2: usize,
    seen2_labelled: usize,
    contradictions_logged: Vec<(u64, String, String)>,
    /// Samples in the exported C3D's columns named by a marker, and those nearest another marker.
    exported_labelled: usize,
    export_errors: usize,
}

fn run_stage(name: &str, scenario: &str, seconds: u32) -> Outcome {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let config = format!(
        "[stage]\nkind = \"sim\"\n\n[sim]\nscenario = \"{scenario}\"\ncameras = 8\nnoise-px = 0.3\n\
         false-blobs-per-frame = 0.5\n\n[sim.active-markers]\nenabled = true\n\n[active-markers]\nenabled = true\n"
    );
    let cfg = Config::parse(&config, "test").unwrap();
    let stage = Stage::new(cfg.sim.clone()).unwrap();
    let names = stage.marker_names();
    let active = stage.active_markers().expect("active markers on");
    assert_eq!(active.names(), names.as_slice(), "every marker is active, in stage order");
    let rate = stage.config().rate_hz;

    let dir = tempfile::tempdir().unwrap();
    let take_dir = record_take(dir.path(), name, &config, &seconds.to_string());
    let take = TakeContents::read(&take_dir).unwrap();
    assert!(take.meta.complete);
    let mut out = Outcome { frames: take.frames.len(), ..Outcome::default() };
    assert!(out.frames as f64 >= 0.95 * f64::from(seconds) * rate, "{} frames", out.frames);
    let first_tick = take.frames.iter().map(|f| f.tick).min().unwrap();
    let index: HashMap<&str, usize> = names.iter().enumerate().map(|(i, n)| (n.as_str(), i)).collect();

    let mut decoded = vec![false; names.len()];
    let mut all_at = None;
    for f in &take.frames {
        let truth = stage.truth(f.tick);
        let label_of: HashMap<u32, &str> = f.labels.iter().map(|l| (l.track, l.name.as_str())).collect();
        // Per marker, whether a point carrying its label is in this frame.
        let mut labelled_here = vec![false; names.len()];
        for p in &f.points {
            let Some(&label) = label_of.get(&p.track) else { continue };
            out.labelled_points += 1;
            let pos = Point3::from(p.position_m);
            let (nearest, d) = nearest_marker(&pos, &truth.markers).unwrap();
            let want = *index.get(label).unwrap_or_else(|| panic!("label {label:?} is no marker"));
            if nearest != want {
                out.label_errors += 1;
                if out.contradictions_logged.len() < 10 {
                    out.contradictions_logged.push((f.tick, label.to_string(), names[nearest].clone()));
                }
            } else {
                labelled_here[want] = true;
                decoded[want] = true;
            }
            if d > 0.01 {
                out.far += 1;
                out.far_max_m = out.far_max_m.max(d);
            }
            out.first_decode_s.get_or_insert((f.tick - first_tick) as f64 / rate);
        }
        if all_at.is_none() && decoded.iter().all(|&d| d) {
            all_at = Some(f.tick);
            out.all_decoded_s = Some((f.tick - first_tick) as f64 / rate);
        }
        if all_at.is_some() {
            for (m, seen_by) in truth.seen_by.iter().enumerate() {
                if seen_by.count_ones() >= 2 {
                    out.seen2 += 1;
                    out.seen2_labelled += usize::from(labelled_here[m]);
                }
            }
        }
    }
    // `mocap export`'s C3D, written and read back: the decoded markers are trajectories named by
    // the marker, and every sample in one is nearest that marker.
    let c3d = mocapd::export::take_to_c3d(&take).unwrap();
    let mut bytes = Vec::new();
    mocap_engine::formats::c3d::write_c3d(&mut bytes, &c3d).unwrap();
    let c3d = mocap_engine::formats::c3d::read_c3d(&bytes).unwrap();
    for (col, label) in c3d.point_labels.iter().enumerate() {
        let Some(&want) = index.get(label.trim()) else {
            assert!(label.starts_with('T'), "column {label:?} is neither a marker nor a track");
            continue;
        };
        for (i, row) in c3d.frames.iter().enumerate() {
            let Some(p) = &row[col] else { continue };
            let tick = u64::from(c3d.first_frame) - 1 + i as u64;
            let pos = Point3::new(f64::from(p.xyz[0]), f64::from(p.xyz[1]), f64::from(p.xyz[2])) / 1e3;
            let truth = stage.truth(tick);
            let nearest = (0..truth.markers.len())
                .min_by(|&a, &b| (truth.markers[a] - pos).norm().total_cmp(&(truth.markers[b] - pos).norm()))
                .unwrap();
            out.exported_labelled += 1;
            out.export_errors += usize::from(nearest != want);
        }
    }
    println!(
        "{name}: {} frames, {} labelled points, {} label errors ({:?}), {} labelled points > 1 cm from \
         every marker (at most {:.1} mm); first decode after {:.3} s, every one of the {} markers decoded after {:?} s; \
         labelled {:.4} of the (marker, frame) pairs seen by 2+ cameras from then on; exported C3D: {} samples \
         in marker columns, {} nearest another marker",
        out.frames,
        out.labelled_points,
        out.label_errors,
        out.contradictions_logged,
        out.far,
        out.far_max_m * 1e3,
        out.first_decode_s.unwrap_or(f64::NAN),
        names.len(),
        out.all_decoded_s,
        out.seen2_labelled as f64 / out.seen2.max(1) as f64,
        out.exported_labelled,
        out.export_errors,
    );
    out
}

/// Labelled points far from every marker are rare (<= 0.1 %) and still nearest their own marker
/// (checked as label errors): biased reconstructions, not labelling mistakes. And `mocap export`
/// carries the labels: its C3D's marker columns hold exactly the labelled points.
fn check_far(o: &Outcome) {
    assert!(o.far * 1000 <= o.labelled_points, "{} of {} labelled points > 1 cm off", o.far, o.labelled_points);
    // The export's marker columns hold exactly the labelled points, none nearest another marker.
    assert_eq!(o.exported_labelled, o.labelled_points, "labelled points in the C3D's marker columns");
    assert_eq!(o.export_errors, 0, "exported samples nearest another marker");
}

/// Crossing hands (the two hands' markers pass within ~3.3 cm, feet cross), 20 s: 0 label errors; the
/// first ids come after two code cycles (2 x 18 frames = 0.3 s); >= 95 % of the reconstructable
/// (marker, frame) pairs labelled once all were decoded (measured 97.1 %: the rest are re-verified
/// after occlusions or re-decoded on new tracks; 98.6 % before the feet crossed each other, since a
/// foot marker the other leg hid comes back on a track that must be verified or decoded again).
#[test]
fn crossing_hands_active_markers_have_no_label_errors() {
    let o = run_stage("crossing-hands", "crossing-hands", 20);
    assert_eq!(o.label_errors, 0, "{:?}", o.contradictions_logged);
    check_far(&o);
    let first = o.first_decode_s.expect("decoded");
    assert!((0.28..1.0).contains(&first), "first decode after {first} s");
    assert!(o.all_decoded_s.is_some(), "every marker decoded at some point");
    let fraction = o.seen2_labelled as f64 / o.seen2 as f64;
    assert!(fraction >= 0.95, "labelled fraction {fraction}");
}

/// Two performers (82 markers, ids 0..82 of the 166-id book) passing near each other, 15 s: 0 label
/// errors, >= 97 % labelled (measured 99.4 %).
#[test]
fn two_performers_active_markers_have_no_label_errors() {
    let o = run_stage("two-performers", "two-performers", 15);
    assert_eq!(o.label_errors, 0, "{:?}", o.contradictions_logged);
    check_far(&o);
    assert!(o.all_decoded_s.is_some(), "every marker decoded at some point");
    let fraction = o.seen2_labelled as f64 / o.seen2 as f64;
    assert!(fraction >= 0.97, "labelled fraction {fraction}");
}

/// The engine's code books equal an independent brute-force Python enumeration of the same
/// definition (tests/python/active_lexicode.py), word for word, for 12, 16 and 18 frames.
#[test]
fn code_book_matches_the_python_reference() {
    let Some(py) = reference_python("json") else { return };
    let out = Command::new(py).arg(python_script("active_lexicode.py")).args(["12", "16", "18"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for len in [12u32, 16, 18] {
        let want: Vec<u32> =
            v[len.to_string()].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        let book = CodeBook::new(CodeBookParams::with_length(len)).unwrap();
        assert_eq!(book.words(), want.as_slice(), "L = {len}");
    }
}
