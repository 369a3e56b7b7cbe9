//! Injected device faults (`[[sim.faults]]`) through the real daemon: garbage from a camera and from
//! the tracker, a stalled camera, a camera whose reader falls behind, and a device clock that steps.
//! Each is handled, counted exactly and never stops the other devices; the take keeps every sample
//! as acquired, so the counts are checked against it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mocap_drivers::Payload;
use mocapd::take::TakeContents;

const RATE: f64 = 120.0;

const CONFIG: &str = r#"
[stage]
kind = "sim"
devices = ["sim:camera:0", "sim:camera:1", "sim:camera:2", "sim:camera:3", "sim:camera:4", "sim:tracker:0"]

[sim]
seed = 11
cameras = 6

[[sim.faults]]
device = "cam1"
kind = "corrupt"
at-s = 1.0
for-s = 1.0

[[sim.faults]]
device = "cam2"
kind = "stall"
at-s = 1.0
for-s = 1.0

[[sim.faults]]
device = "cam3"
kind = "slow-consumer"
at-s = 1.0
for-s = 1.0

[[sim.faults]]
device = "tracker0"
kind = "clock-jump"
at-s = 1.5
jump-ms = -400.0

[[sim.faults]]
device = "tracker0"
kind = "corrupt"
at-s = 3.0
for-s = 0.5
"#;

/// Each test runs a 6-camera daemon in real time; on a 2-core machine two at once starve each other's
/// camera threads (frames late past the assembly window, reads behind their deadlines), which is not
/// what these tests measure. They take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn seqs(take: &TakeContents, name: &str) -> Vec<u64> {
    let idx = take.meta.devices.iter().find(|d| d.info.name == name).unwrap().index;
    take.samples.iter().filter(|s| s.device.0 == idx).map(|s| s.seq).collect()
}

#[test]
fn injected_faults_are_handled_and_counted_exactly() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let tmp = tempfile::tempdir().unwrap();
    let (take_dir, summary) = run(tmp.path(), "5", true);
    let take = TakeContents::read(&take_dir.unwrap()).unwrap();

    // cam1 sent NaN, infinite and out-of-image centroids for a second: the take keeps them as
    // acquired; reconstruction dropped exactly those.
    let (w, h) = (1280.0, 1024.0);
    let mut bad = 0u64;
    let mut bad_outside = 0u64;
    for s in &take.samples {
        if let Payload::Centroids(f) = &s.payload {
            let n = f
                .centroids
                .iter()
                .filter(|c| {
                    !(c.x.is_finite()
                        && c.y.is_finite()
                        && c.x >= -0.5
                        && c.y >= -0.5
                        && c.x <= w - 0.5
                        && c.y <= h - 0.5)
                })
                .count() as u64;
            bad += n;
            let t = s.seq as f64 / RATE;
            if !(1.0..2.0).contains(&t) {
                bad_outside += n;
            }
        }
    }
    assert!(bad > 1000, "{bad} invalid centroids");
    assert_eq!(bad_outside, 0);

    // A machine that holds the whole process back for longer than the cameras' queue (4 frames,
    // 33 ms; a loaded CI machine once did, for 70 ms) makes every camera lose the frames it could not
    // queue, as a real V4L2 camera would. Those losses are not the faults'. A pause of barely more
    // than the queue loses a frame in the cameras whose threads the scheduler resumes last and none in
    // the others, so: a frame a faulted camera lost outside its fault was lost by a camera whose
    // delivery has no fault (cam0, cam1 or cam4) within 8 ticks too, or lies in a loss of at most 3
    // frames, 12 of them at most in all. (Checked by hand, pausing the daemon with SIGSTOP for
    // 40-110 ms at random every 0.3-0.7 s.)
    let first = take.frames.first().unwrap().tick;
    let last = take.frames.last().unwrap().tick;
    let lost = |cam: &str| -> Vec<u64> {
        let s = seqs(&take, cam);
        (first..=last).filter(|k| s.binary_search(k).is_err()).collect()
    };
    let healthy_lost: Vec<u64> = ["cam0", "cam1", "cam4"].iter().flat_map(|c| lost(c)).collect();
    let held_back_frames = ["cam0", "cam1", "cam4"].iter().map(|c| lost(c).len()).max().unwrap_or(0) as u64;
    assert!(held_back_frames <= 60, "the machine held the cameras back for {held_back_frames} frames");
    let not_the_machines = |cam: &str, fault: &dyn Fn(u64) -> bool| {
        let outside: Vec<u64> = lost(cam).into_iter().filter(|&k| !fault(k)).collect();
        let unshared: Vec<u64> =
            outside.iter().copied().filter(|&k| !healthy_lost.iter().any(|&h| h + 8 >= k && h <= k + 8)).collect();
        // The unshared losses as runs of consecutive frames.
        let mut runs: Vec<(u64, u64)> = Vec::new();
        for &k in &unshared {
            match runs.last_mut() {
                Some(r) if r.1 + 1 == k => r.1 = k,
                _ => runs.push((k, k)),
            }
        }
        assert!(
            runs.iter().all(|r| r.1 - r.0 < 3) && unshared.len() <= 12,
            "{cam} lost frames {runs:?} outside its fault that no camera without faults lost near them (theirs: {healthy_lost:?})"
        );
    };

    // cam2 stalled: nothing in [1, 2) s, everything else there.
    let s2 = seqs(&take, "cam2");
    assert!(s2.iter().all(|&k| !(1.0..2.0).contains(&(k as f64 / RATE))));
    not_the_machines("cam2", &|k| (120..240).contains(&k));

    // cam3's reader was slow: it lost frames, only inside the window.
    let lost3 = lost("cam3");
    assert!(lost3.len() > 20, "cam3 lost only {} frames", lost3.len());
    not_the_machines("cam3", &|k| (0.9..2.1).contains(&(k as f64 / RATE)));

    // Exact accounting: every frame set's missing cameras are the ticks some camera did not deliver,
    // plus the samples that came after their set had gone (cam3's, behind its slow reader).
    let mut not_delivered = 0u64;
    for cam in ["cam0", "cam1", "cam2", "cam3", "cam4"] {
        let s = seqs(&take, cam);
        not_delivered += (first..=last).filter(|k| s.binary_search(k).is_err()).count() as u64;
    }
    let missing: u64 = take.frames.iter().map(|f| u64::from(f.cameras_missing)).sum();
    // A tick whose every camera sample came after a later tick's set had gone (a loaded machine can
    // hold all five camera threads back past the 25 ms window) has no frame set: the core counts it,
    // and each of its five cameras' samples is either not delivered or late.
    let skipped = summary["core"]["ticks_without_frames"].as_u64().unwrap();
    assert_eq!(take.frames.len() as u64 + skipped, last - first + 1, "ticks without a frame set, uncounted");
    assert!(skipped <= 10 + held_back_frames, "{skipped} ticks without a frame set");
    let late = summary["core"]["late_samples"].as_u64().unwrap();
    assert!(late > 0, "the slow reader's frames were all on time?");
    assert_eq!(missing + 5 * skipped, not_delivered + late);
    assert_eq!(summary["camera_frames_missing"].as_u64().unwrap(), missing);
    assert!(summary["core"]["invalid_centroids"].as_u64().unwrap() == bad, "{}", summary["core"]);

    // Reconstruction went on through all of it: outside the camera faults (and their 0.4 s tail) nearly
    // every marker of 41 in a whole frame set; inside them (two of five cameras impaired, one mostly
    // garbage) fewer, never none while no more than the two faulted cameras are missing. (The first
    // 0.4 s after the faults end keep the fault bound: one loaded run gave 25 points at 2.28 s, while
    // the stalled and slow cameras catch up.) A set that the machine's pauses left short of cameras
    // has no bound: which markers 3 or fewer cameras see is the stage's geometry, not the daemon.
    let fault = |t: f64| (1.0..2.5).contains(&t);
    for f in &take.frames {
        let t = f.tick as f64 / RATE;
        let least = match f.cameras_missing {
            0 if !fault(t) => 30,
            0..=2 if fault(t) => 5,
            _ => 0,
        };
        assert!(
            f.points.len() >= least,
            "{} points at {t:.3} s ({} cameras missing, {} out of sync); the frames around it: {:?}",
            f.points.len(),
            f.cameras_missing,
            f.out_of_sync,
            take.frames
                .iter()
                .filter(|g| g.tick + 3 >= f.tick && g.tick <= f.tick + 3)
                .map(|g| (g.tick, g.points.len(), g.cameras_missing))
                .collect::<Vec<_>>()
        );
    }
    let short = take.frames.iter().filter(|f| !fault(f.tick as f64 / RATE) && f.cameras_missing > 0).count() as u64;
    assert!(short <= 4 * held_back_frames + 10, "{short} frame sets outside the faults lacked cameras");

    // The tracker: poses before, between and after its faults; none malformed.
    let poses: Vec<(f64, [f64; 4])> = take
        .samples
        .iter()
        .filter_map(|s| match &s.payload {
            Payload::Pose(p) => {
                Some(((s.host_time.0 - take.meta.start_monotonic_ns) as f64 * 1e-9, p.orientation_wxyz))
            }
            _ => None,
        })
        .collect();
    for (a, b) in [(0.5, 1.4), (1.6, 2.9), (3.8, 4.8)] {
        let n = poses.iter().filter(|(t, _)| (a..b).contains(t)).count() as f64;
        let expected = (b - a) * 240.0;
        assert!(n > 0.9 * expected, "{n} poses in [{a}, {b}) s, expected {expected}");
    }
    let in_garble = poses.iter().filter(|(t, _)| (3.05..3.45).contains(t)).count();
    assert!(in_garble < 10, "{in_garble} poses decoded from garbled bytes");
    for (_, q) in &poses {
        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-3, "a malformed quaternion {q:?} got through");
    }
}

/// `mocapd run --duration SECONDS` on [`CONFIG`] (recording when asked): the take folder and the
/// summary.
fn run(dir: &std::path::Path, seconds: &str, record: bool) -> (Option<std::path::PathBuf>, serde_json::Value) {
    let config = dir.join("c.toml");
    std::fs::write(&config, CONFIG).unwrap();
    let summary = dir.join("s.json");
    let mut cmd = std::process::Command::new(mocap_tests::binary("mocapd"));
    cmd.args(["run", "--duration", seconds, "--config"]).arg(&config).arg("--summary-json").arg(&summary);
    cmd.arg("--takes").arg(dir.join("takes"));
    if record {
        cmd.arg("--record");
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    (s["take_dir"].as_str().map(std::path::PathBuf::from), s)
}

#[test]
fn a_device_clock_step_restarts_the_clock_fit() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let tmp = tempfile::tempdir().unwrap();
    let (_, s) = run(tmp.path(), "4", false);
    let fit = &s["clock_fits"][0];
    assert_eq!(fit["device"], "tracker0");
    assert_eq!(fit["steps"], 1, "{fit}");
    // After the step the fit is of the new clock alone: its residual spread is the reads' jitter
    // (hundreds of us here), not the 400 ms step. (Its drift, from 2.5 s of pairs with that jitter, is
    // only good to ~100 ppm, so it is not asserted.)
    assert!(fit["jitter_us"].as_f64().unwrap() < 2000.0, "{fit}");
}
