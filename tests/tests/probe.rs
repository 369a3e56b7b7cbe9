//! The real serial path end to end: the production Liberty driver over the real serial transport over
//! a kernel pty, with the simulated Liberty (`SimLibertyTransport`) playing the device behind the
//! master; and the `mocap probe` / `mocap devices` commands.
//!
//! Truth: every pose must equal the stage's measurement (`Stage::tracker_measurement_signed`, noise
//! included) of one record sampled no later than the pose's host stamp and at most 12 records
//! (50 ms at 240 Hz) earlier. Tolerance 1e-5 m and 1e-5 rad: the wire carries f32 inches and an f32
//! quaternion (rounding ~2e-7 m, ~1e-7 rad); consecutive records differ by millimetres (walking
//! segment at ~1.4 m/s, plus 0.5 mm noise), so a pose matching the wrong record cannot pass.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mocap_drivers::hardware::HardwareFactory;
use mocap_drivers::pty::PtyDevice;
use mocap_drivers::time::monotonic_now;
use mocap_drivers::{Driver, ErrorKind, HostTime, Payload, Sample, Selector};
use mocap_sim::{SimLibertyTransport, Stage, StageConfig};
use nalgebra::{Quaternion, UnitQuaternion};
use serde_json::Value;

/// How many records back from the latest due one a pose may be (delivery latency allowance).
const WINDOW: i64 = 12;

fn stage() -> Arc<Stage> {
    Arc::new(Stage::new(StageConfig::default()).unwrap())
}

/// The record a pose delivered at `host_ns` is, if it matches one (see the module docs).
fn match_record(stage: &Stage, start: HostTime, host_ns: i64, pos: [f64; 3], wxyz: [f64; 4]) -> Option<i64> {
    let t = (host_ns - start.0) as f64 * 1e-9;
    let latest = stage.tracker_record_at_or_after_signed(t);
    let q = UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]));
    (latest - WINDOW..=latest).rev().find(|&k| {
        let Some(m) = stage.tracker_measurement_signed(k) else { return false };
        let dp = (0..3).map(|a| (m.position_source_m[a] - pos[a]).abs()).fold(0.0, f64::max);
        dp < 1e-5 && q.angle_to(&m.orientation_source) < 1e-5
    })
}

/// Record indices of `poses` (host ns, position, quaternion, device ns), all matched, strictly
/// increasing; returns them and the device-time check's worst error (ms).
fn check_against_truth(stage: &Stage, start: HostTime, poses: &[(i64, [f64; 3], [f64; 4], i64)]) -> (Vec<i64>, f64) {
    let ks: Vec<i64> = poses
        .iter()
        .enumerate()
        .map(|(i, (h, p, q, _))| {
            match_record(stage, start, *h, *p, *q).unwrap_or_else(|| panic!("pose {i} matches no recent record"))
        })
        .collect();
    assert!(ks.windows(2).all(|w| w[1] > w[0]), "records in order, none repeated: {ks:?}");
    // Device time advances as the device clock between the records (1 ms timestamp resolution).
    let last = poses.len() - 1;
    let base = poses.len() / 4; // after the first quarter: past any record sent before the `Q0` clear
    let truth_dev = |k: i64| stage.tracker_truth_signed(k).unwrap().device_time_s;
    let mut worst: f64 = 0.0;
    for i in base..=last {
        let dev_ms = (poses[i].3 - poses[base].3) as f64 / 1e6;
        let truth_ms = (truth_dev(ks[i]) - truth_dev(ks[base])) * 1e3;
        worst = worst.max((dev_ms - truth_ms).abs());
    }
    (ks, worst)
}

fn pose_tuple(s: &Sample) -> (i64, [f64; 3], [f64; 4], i64) {
    match &s.payload {
        Payload::Pose(p) => (s.host_time.0, p.position_m, p.orientation_wxyz, s.device_time.map_or(0, |d| d.0)),
        other => panic!("not a pose: {other:?}"),
    }
}

fn read_poses(d: &mut dyn Driver, n: usize) -> Vec<Sample> {
    let t0 = Instant::now();
    let mut out = Vec::new();
    while out.len() < n {
        assert!(t0.elapsed() < Duration::from_secs(10), "only {} samples in 10 s", out.len());
        match d.read(Duration::from_millis(200)) {
            Ok(s) => out.push(s),
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => panic!("{e}"),
        }
    }
    out
}

fn liberty_over_pty(
    streaming: bool,
) -> (
    Arc<Stage>,
    HostTime,
    PtyDevice<SimLibertyTransport>,
    mocap_drivers::polhemus::LibertyDriver<mocap_drivers::serial::SerialTransport>,
) {
    let s = stage();
    let start = monotonic_now();
    let mut device = SimLibertyTransport::new(s.clone(), start);
    if streaming {
        use mocap_drivers::transport::Transport;
        device.write(b"F1\rO*,2,7,8,0\rC\r").unwrap();
    }
    let pty = PtyDevice::spawn(device).unwrap();
    if streaming {
        std::thread::sleep(Duration::from_millis(500)); // ~120 records (4.9 kB) pile up in the tty
    }
    let sel: Selector = format!("liberty:serial:{}:115200", pty.slave_path().display()).parse().unwrap();
    let driver = HardwareFactory::new().open_liberty_serial(&sel, pty.slave_path(), 115_200).unwrap();
    (s, start, pty, driver)
}

/// 240 poses (one second) from the real driver over the pty equal the stage's measurements, with at
/// most 2 records lost, and the device clock follows the stage's to the 1 ms timestamp resolution.
#[test]
fn liberty_over_a_kernel_pty_matches_truth() {
    let (s, start, pty, mut d) = liberty_over_pty(false);
    d.start().unwrap();
    let samples = read_poses(&mut d, 240);
    let poses: Vec<_> = samples.iter().map(pose_tuple).collect();
    let (ks, worst_dev_ms) = check_against_truth(&s, start, &poses);
    let lost = (ks[ks.len() - 1] - ks[0]) as usize + 1 - ks.len();
    println!("pty: 240 poses, records {}..={}, {lost} lost, device-time error {worst_dev_ms:.3} ms", ks[0], ks[239]);
    assert!(lost <= 2, "{lost} records lost");
    assert!(worst_dev_ms <= 1.0 + 1e-9, "{worst_dev_ms} ms");
    let stats = d.stats();
    assert_eq!(stats.resets, 0);
    d.stop().unwrap();
    let (dev, _) = pty.close().unwrap();
    assert_eq!(dev.stats().timestamp_clears, 1, "the driver's Q0 reached the device");
    assert!(!dev.is_continuous(), "the driver's stop (P) reached the device");
}

/// Garbage injected between device chunks is skipped: the parser resyncs, at most the record it cut
/// is lost, and the poses after it still match the truth.
#[test]
fn garbage_mid_stream_resyncs() {
    use rand::{Rng, SeedableRng};
    let (s, start, pty, mut d) = liberty_over_pty(false);
    d.start().unwrap();
    let before = read_poses(&mut d, 48);
    // Seeded bytes without 'L' or 'P' (the first byte of every preamble), so no false record can start.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(6);
    let garbage: Vec<u8> = (0..300).map(|_| rng.gen::<u8>()).filter(|b| *b != b'L' && *b != b'P').collect();
    let discarded0 = d.stats().parser.bytes_discarded;
    pty.inject(&garbage);
    let after = read_poses(&mut d, 96);
    let stats = d.stats();
    let discarded = stats.parser.bytes_discarded - discarded0;
    println!("garbage: {} bytes injected, {discarded} discarded, {} resyncs", garbage.len(), stats.parser.resyncs);
    assert!(discarded >= garbage.len() as u64, "{discarded}");
    assert!(discarded <= garbage.len() as u64 + 2 * 41, "at most the cut record beside the garbage: {discarded}");
    assert!(stats.parser.resyncs >= 1);
    let all: Vec<_> = before.iter().chain(after.iter()).map(pose_tuple).collect();
    let (ks, _) = check_against_truth(&s, start, &all);
    let lost = (ks[ks.len() - 1] - ks[0]) as usize + 1 - ks.len();
    assert!(lost <= 3, "{lost} records lost");
    drop(pty);
}

/// The far end closing (the master side of the pty) is a Disconnected error from the driver, at once.
#[test]
fn far_end_closing_is_disconnected() {
    let (_s, _start, pty, mut d) = liberty_over_pty(false);
    d.start().unwrap();
    read_poses(&mut d, 10);
    pty.close().unwrap();
    let t0 = Instant::now();
    let err = loop {
        match d.read(Duration::from_millis(200)) {
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(2), "samples keep coming after the close"),
            Err(e) => break e,
        }
    };
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    assert!(matches!(err, mocap_drivers::DriverError::Disconnected { .. }), "{err}");
    assert!(t0.elapsed() < Duration::from_millis(500), "{:?}", t0.elapsed());
}

fn mocap(args: &[&str]) -> std::process::Output {
    Command::new(mocap_tests::binary("mocap")).args(args).output().unwrap()
}

fn json_lines(out: &std::process::Output) -> Vec<Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}

/// `mocap probe sim:camera:0 --duration 1 --json`: one centroid line per 120 Hz tick (100..=121 in a
/// second, allowing start-up), with the contract keys and strictly increasing host times.
#[test]
fn probe_sim_camera_json() {
    let out = mocap(&["probe", "sim:camera:0", "--duration", "1", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = json_lines(&out);
    println!("sim:camera:0: {} lines", lines.len());
    assert!((100..=121).contains(&lines.len()), "{}", lines.len());
    for v in &lines {
        assert_eq!(v["kind"], "centroids");
        assert_eq!(v["device"], "cam0");
        assert!(v["device_time_ns"].is_null());
        assert!(v["count"].as_u64().unwrap() > 0);
    }
    let hosts: Vec<i64> = lines.iter().map(|v| v["host_time_ns"].as_i64().unwrap()).collect();
    assert!(hosts.windows(2).all(|w| w[1] > w[0]));
    // 120 Hz: consecutive frames 8.33 ms apart (dropped frames would be multiples).
    let gap = (hosts[1] - hosts[0]) as f64 / 1e6;
    assert!((gap - 1000.0 / 120.0).abs() < 0.01 || gap > 16.0, "{gap} ms");
}

/// `mocap probe liberty:serial:<pty slave> --duration 1 --json` with the simulated Liberty already
/// streaming behind the master before the probe opens it: ~240 pose lines, each matching the truth.
#[test]
fn probe_liberty_over_pty_json() {
    let (s, start, pty, driver) = liberty_over_pty(true);
    drop(driver); // the probe opens the port itself
    let sel = format!("liberty:serial:{}:115200", pty.slave_path().display());
    let out = mocap(&["probe", &sel, "--duration", "1", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = json_lines(&out);
    println!("{sel}: {} lines", lines.len());
    assert!((200..=241).contains(&lines.len()), "{}", lines.len());
    let f3 = |v: &Value| -> [f64; 3] { [0, 1, 2].map(|i| v[i].as_f64().unwrap()) };
    let f4 = |v: &Value| -> [f64; 4] { [0, 1, 2, 3].map(|i| v[i].as_f64().unwrap()) };
    let poses: Vec<_> = lines
        .iter()
        .map(|v| {
            assert_eq!(v["kind"], "pose");
            assert_eq!(v["station"], 0);
            assert!(v["device"].as_str().unwrap().starts_with("liberty-"));
            (
                v["host_time_ns"].as_i64().unwrap(),
                f3(&v["position_m"]),
                f4(&v["orientation_wxyz"]),
                v["device_time_ns"].as_i64().unwrap(),
            )
        })
        .collect();
    let (ks, worst_dev_ms) = check_against_truth(&s, start, &poses);
    let lost = (ks[ks.len() - 1] - ks[0]) as usize + 1 - ks.len();
    println!(
        "probe over pty: records {}..={}, {lost} lost, device-time error {worst_dev_ms:.3} ms",
        ks[0],
        ks[ks.len() - 1]
    );
    assert!(lost <= 3, "{lost} records lost");
    assert!(worst_dev_ms <= 1.0 + 1e-9, "{worst_dev_ms} ms");
    let (dev, _) = pty.close().unwrap();
    // ~120 records piled up in the tty during the 500 ms before the probe opened it: the probe flushed
    // them (its first pose is a record due after the open), and re-initialised the device (one `Q0`).
    assert!(ks[0] >= 110, "first pose is record {} (stale backlog delivered?)", ks[0]);
    // Every pose is a record the device sent: within the first and last it produced (the first is
    // the one due when it began streaming, some ms after the stage's start: 2 and 7 records late on
    // loaded CI machines), and no more poses than records.
    let st = dev.stats();
    let (first, last) = (st.first_record.unwrap(), st.last_record.unwrap());
    assert!(
        first <= ks[0] && ks[ks.len() - 1] <= last,
        "poses {}..={} from records {first}..={last}: {st:?}",
        ks[0],
        ks[ks.len() - 1]
    );
    assert!(st.records_sent >= ks.len() as u64, "{st:?}");
    assert_eq!(dev.stats().timestamp_clears, 1);
}

/// A missing node: exit 1 and one line naming the selector and what to do.
#[test]
fn probe_missing_node_is_not_found() {
    let out = mocap(&["probe", "liberty:serial:/dev/ttyUSB_mocap_missing:115200", "--duration", "1"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("no device matches `liberty:serial:/dev/ttyUSB_mocap_missing:115200`"), "{err}");
    assert!(err.contains("mocap devices"), "{err}");
    assert!(out.stdout.is_empty());
}

/// `mocap devices --json` parses and lists the default stage's 8 cameras and its tracker, accessible.
#[test]
fn devices_json_lists_the_sim_devices() {
    let out = mocap(&["devices", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v.as_array().unwrap();
    for r in rows {
        for key in ["selector", "name", "access", "hint"] {
            assert!(r.get(key).is_some(), "{key} missing in {r}");
        }
        assert!(["ok", "permission-denied", "busy"].contains(&r["access"].as_str().unwrap()), "{r}");
        let _: Selector = r["selector"].as_str().unwrap().parse().unwrap();
    }
    let sims: Vec<&str> =
        rows.iter().filter(|r| r["factory"] == "sim").map(|r| r["selector"].as_str().unwrap()).collect();
    let want: Vec<String> =
        (0..8).map(|i| format!("sim:camera:{i}")).chain(std::iter::once("sim:tracker:0".to_string())).collect();
    assert_eq!(sims, want);
    assert!(rows.iter().filter(|r| r["factory"] == "sim").all(|r| r["access"] == "ok" && r["hint"].is_null()));
}

/// The daemon opens real hardware named in `[stage] devices` beside the simulated stage's cameras:
/// `mocapd run --record` with two simulated cameras and the serial Liberty behind a kernel pty. The
/// take holds the tracker's poses under its own bus index, each equal to the simulated Liberty's
/// measurement (the same truth as above), and the cameras' frames reconstructed as usual.
#[test]
fn mocapd_records_a_serial_tracker_beside_the_simulated_cameras() {
    let (s, start, pty, driver) = liberty_over_pty(false);
    drop(driver);
    let sel = format!("liberty:serial:{}:115200", pty.slave_path().display());
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("c.toml");
    std::fs::write(
        &config,
        format!(
            "[stage]\nkind = \"sim\"\ndevices = [\"sim:camera:0\", \"sim:camera:1\", \"{sel}\"]\n[sim]\ncameras = 2\n"
        ),
    )
    .unwrap();
    let summary = tmp.path().join("s.json");
    let out = Command::new(mocap_tests::binary("mocapd"))
        .args(["run", "--duration", "2", "--record", "--config"])
        .arg(&config)
        .arg("--takes")
        .arg(tmp.path().join("takes"))
        .arg("--summary-json")
        .arg(&summary)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sum: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let take = mocapd::take::TakeContents::read(std::path::Path::new(sum["take_dir"].as_str().unwrap())).unwrap();
    let dev = take.meta.devices.iter().find(|d| d.info.name.starts_with("liberty-")).expect("the Liberty in the take");
    assert_eq!(dev.index, 2, "the tracker's bus index is its place in [stage] devices");
    let poses: Vec<_> = take.samples.iter().filter(|x| x.device.0 == dev.index).map(pose_tuple).collect();
    // 2 s at 240 Hz; the take starts when the devices do, so allow the open and re-initialisation.
    assert!(poses.len() >= 400, "{} poses", poses.len());
    let (ks, _) = check_against_truth(&s, start, &poses);
    let lost = (ks[ks.len() - 1] - ks[0]) as usize + 1 - ks.len();
    assert!(lost <= 3, "{lost} records lost");
    assert!(take.frames.len() >= 200, "{} frame sets from the simulated cameras", take.frames.len());
    // Two cameras see a part of the performer's 41 markers; every frame set should still give points.
    let mut counts: Vec<usize> = take.frames.iter().map(|f| f.points.len()).collect();
    counts.sort_unstable();
    println!(
        "points per frame: min {} median {} max {}",
        counts[0],
        counts[counts.len() / 2],
        counts[counts.len() - 1]
    );
    let with_points = counts.iter().filter(|&&n| n >= 5).count();
    assert!(with_points * 10 >= take.frames.len() * 9, "{with_points} of {} frames reconstructed", take.frames.len());
    drop(pty);
}
