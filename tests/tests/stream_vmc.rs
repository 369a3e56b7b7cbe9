#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The OSC / VMC stream end to end, received by a client nobody here wrote: python-osc's
//! `BlockingOSCUDPServer` (`tests/python/osc_receiver.py`) listens on 127.0.0.1:39639, the real daemon
//! runs the default simulated stage for 3 s with `--record --stream vmc=127.0.0.1:39639`, and what
//! python-osc decoded is checked against the take the same run recorded. A second test runs the live
//! skeleton and checks the VMC bones against the simulator's truth.
//!
//! Needs `pip install python-osc==1.10.2` in `$MOCAPD_PYTHON` (skipped with a message otherwise, a
//! failure under `CI=true`):
//!
//! ```text
//! MOCAPD_PYTHON=/tmp/venv-stream/bin/python cargo test -p mocap-tests --release --test stream_vmc -- --nocapture
//! ```

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};

use mocap_drivers::Payload;
use mocap_sim::performer::{L_KNEE, PELVIS, R_KNEE};
use mocap_tests::{binary, python_script, reference_python};
use mocapd::take::TakeContents;
use serde_json::Value;

const PORT: &str = "39639";

/// Kills the receiver if the test fails before it is done.
struct Receiver(Child);

impl Drop for Receiver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `osc_receiver.py` on `port` and wait for its "ready" line; its stdout is returned to read
/// the JSON from once the daemon is done.
fn start_receiver(py: &std::path::Path, port: &str) -> (Receiver, BufReader<ChildStdout>) {
    let mut rx = Receiver(
        Command::new(py)
            .arg(python_script("osc_receiver.py"))
            .args(["--port", port, "--seconds", "40", "--idle", "1.5"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut rx_out = BufReader::new(rx.0.stdout.take().unwrap());
    let mut line = String::new();
    rx_out.read_line(&mut line).unwrap();
    if line.trim() != "ready" {
        let mut err = String::new();
        rx.0.stderr.take().unwrap().read_to_string(&mut err).unwrap();
        panic!("osc_receiver.py did not start: {line}{err}");
    }
    (rx, rx_out)
}

/// One frame as received: the bundle it came in and what it carried.
#[derive(Debug, Default)]
struct Received {
    frame: i64,
    count: usize,
    time_tag: u64,
    time_tag_s: f64,
    recv_time: f64,
    stage_time: Option<f64>,
    ok: Vec<Value>,
    /// (name, px, py, pz, qx, qy, qz, qw) as sent, VMC frame.
    trackers: Vec<(String, [f64; 7])>,
    /// (id, x, y, z), our world frame.
    markers: Vec<(i64, [f64; 3])>,
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn int(v: &Value) -> i64 {
    v.as_i64().unwrap_or_else(|| panic!("not an integer: {v}"))
}

/// Group the received packets into frames: a `/mocap/frame` starts one (the VMC messages before it
/// in the same bundle belong to it); `/mocap/marker`s belong to the last frame started.
fn frames_of(packets: &[Value]) -> Vec<Received> {
    let mut frames: Vec<Received> = Vec::new();
    for p in packets {
        let time_tag = p["time_tag"].as_u64().expect("every packet is a bundle with a time tag");
        let mut head = Received {
            time_tag,
            time_tag_s: num(&p["time_tag_s"]),
            recv_time: num(&p["recv_time"]),
            ..Received::default()
        };
        for m in p["messages"].as_array().unwrap() {
            let m = m.as_array().unwrap();
            let args = &m[1..];
            match m[0].as_str().unwrap() {
                "/VMC/Ext/OK" => head.ok = args.to_vec(),
                "/VMC/Ext/T" => head.stage_time = Some(num(&args[0])),
                "/VMC/Ext/Tra/Pos" => {
                    assert_eq!(args.len(), 8, "{m:?}");
                    let v: Vec<f64> = args[1..].iter().map(num).collect();
                    head.trackers.push((args[0].as_str().unwrap().to_string(), v.try_into().unwrap()));
                }
                "/mocap/frame" => {
                    let mut f = std::mem::take(&mut head);
                    (head.time_tag, head.time_tag_s, head.recv_time) = (f.time_tag, f.time_tag_s, f.recv_time);
                    f.frame = int(&args[0]);
                    f.count = int(&args[1]) as usize;
                    frames.push(f);
                }
                "/mocap/marker" => {
                    let f = frames.last_mut().expect("a marker before any /mocap/frame");
                    assert_eq!(f.time_tag, time_tag, "a frame's parts share its time tag");
                    f.markers.push((int(&args[0]), [num(&args[1]), num(&args[2]), num(&args[3])]));
                }
                other => panic!("unexpected {other}"),
            }
        }
    }
    frames
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The daemon streams every frame to a python-osc receiver:
/// - every packet is an OSC bundle with a time tag; python-osc sees no other addresses;
/// - frames arrive at the stage rate: at most 1 % of the take's frames missing (UDP on loopback), frame
///   numbers increasing, and the arrival rate over the run within 5 % of 120 Hz (arrival jitters by the
///   pipeline's assembly window, a few ms, over a ~3 s span);
/// - time tags: consecutive tags differ exactly as the take's capture times do (to 2 ns: NTP units are
///   0.23 ns), and each is a wall-clock instant 0..250 ms before python-osc received it;
/// - `/VMC/Ext/OK` is `1`, `/VMC/Ext/T` is the stage time tick / 120 as float32;
/// - every frame's markers equal the take's Frame3D points of that tick: same count, ids and order,
///   and each coordinate equal to the take's f64 rounded to float32 (bit for bit);
/// - `/VMC/Ext/Tra/Pos tracker0` carries a unit quaternion (|q| = 1 within 1e-5, float32) and, mapped
///   back from VMC's frame ((x, z, y); q -> (w, -x, -z, -y)), equals one of the tracker's recorded pose
///   samples (position bit for bit in float32, quaternion within 1e-6);
/// - the summary's `streams` entry for vmc: every frame sent, none dropped, latencies reported.
#[test]
fn vmc_stream_matches_the_take() {
    let Some(py) = reference_python("pythonosc") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let takes = tmp.path().join("takes");
    let summary_path = tmp.path().join("summary.json");

    let (mut rx, mut rx_out) = start_receiver(&py, PORT);

    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", "3", "--record", "--takes"])
        .arg(&takes)
        .arg("--summary-json")
        .arg(&summary_path)
        .args(["--stream", &format!("vmc=127.0.0.1:{PORT}")])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mocapd run failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    println!("{stdout}");
    let take_dir = stdout
        .lines()
        .find_map(|l| l.strip_prefix("recording take "))
        .map(PathBuf::from)
        .expect("mocapd prints `recording take <dir>`");

    let mut json = String::new();
    rx_out.read_to_string(&mut json).unwrap();
    let status = rx.0.wait().unwrap();
    let mut rx_err = String::new();
    rx.0.stderr.take().unwrap().read_to_string(&mut rx_err).unwrap();
    assert!(status.success(), "osc_receiver.py failed ({status}): {rx_err}");
    let got: Value = serde_json::from_str(json.trim()).unwrap_or_else(|e| panic!("{e}: {json}"));
    assert_eq!(got["unhandled"].as_u64(), Some(0), "python-osc saw other addresses");
    let packets = got["packets"].as_array().unwrap();
    let frames = frames_of(packets);

    let take = TakeContents::read(&take_dir).unwrap();
    assert!(take.truncated.is_none(), "{:?}", take.truncated);
    let by_tick: HashMap<u64, &mocapd::take::Frame3D> = take.frames.iter().map(|f| (f.tick, f)).collect();
    println!(
        "received {} packets, {} frames; the take has {} frames (ticks {:?}..{:?})",
        packets.len(),
        frames.len(),
        take.frames.len(),
        take.frames.first().map(|f| f.tick),
        take.frames.last().map(|f| f.tick)
    );

    // Rate and completeness.
    assert!(take.frames.len() >= 340, "take of {} frames", take.frames.len());
    let missing = take.frames.len() as i64 - frames.len() as i64;
    assert!(missing >= 0 && missing * 100 <= take.frames.len() as i64, "{missing} frames missing");
    assert!(frames.windows(2).all(|w| w[1].frame > w[0].frame), "frame numbers not increasing");
    let (first, last) = (&frames[0], &frames[frames.len() - 1]);
    let arrival_hz = (last.frame - first.frame) as f64 / (last.recv_time - first.recv_time);
    let per_second = (frames.len() - 1) as f64 / (last.recv_time - first.recv_time);
    println!("arrival rate {arrival_hz:.2} Hz (frame numbers), {per_second:.2} frames/s received");
    assert!((arrival_hz - 120.0).abs() <= 6.0, "arrival rate {arrival_hz} Hz");
    assert!((per_second - 120.0).abs() <= 6.0, "{per_second} frames/s");

    // Time tags.
    let take_first = by_tick[&(first.frame as u64)];
    let mut transit = Vec::new();
    for f in &frames {
        let t = by_tick.get(&(f.frame as u64)).unwrap_or_else(|| panic!("frame {} not in the take", f.frame));
        let dt_tag = (f.time_tag as i128 - first.time_tag as i128) * 1_000_000_000;
        let dt_tag_ns = (dt_tag as f64 / 4_294_967_296.0).round() as i64;
        let dt_capture = t.host_time.0 - take_first.host_time.0;
        assert!((dt_tag_ns - dt_capture).abs() <= 2, "frame {}: tag step {dt_tag_ns} ns vs {dt_capture} ns", f.frame);
        let age = f.recv_time - f.time_tag_s;
        assert!((0.0..0.25).contains(&age), "frame {}: received {age} s after its time tag", f.frame);
        transit.push(age * 1e6);
    }
    println!(
        "capture (time tag) to python-osc receipt: p50 {:.0} us, p99 {:.0} us",
        quantile(&mut transit, 0.5),
        quantile(&mut transit, 0.99)
    );

    // VMC status and time, markers.
    for f in &frames {
        let t = by_tick[&(f.frame as u64)];
        assert_eq!(f.ok, vec![Value::from(1)], "frame {}", f.frame);
        let stage = f.stage_time.unwrap_or_else(|| panic!("frame {} without /VMC/Ext/T", f.frame));
        assert_eq!((stage as f32).to_bits(), ((t.tick as f64 / 120.0) as f32).to_bits(), "frame {}", f.frame);
        assert_eq!(f.count, t.points.len(), "frame {}: marker count", f.frame);
        assert_eq!(f.markers.len(), t.points.len(), "frame {}: markers received", f.frame);
        for ((id, xyz), p) in f.markers.iter().zip(&t.points) {
            assert_eq!(*id, i64::from(p.track), "frame {}", f.frame);
            for (k, (got, want)) in xyz.iter().zip(p.position_m).enumerate() {
                assert_eq!(
                    (*got as f32).to_bits(),
                    (want as f32).to_bits(),
                    "frame {} marker {id} axis {k}: {got} vs {want}",
                    f.frame
                );
            }
        }
    }
    let points: usize = frames.iter().map(|f| f.markers.len()).sum();
    assert!(points > frames.len() * 30, "{points} markers in {} frames", frames.len());

    // The tracker.
    let tracker = take.meta.devices.iter().find(|d| d.info.name == "tracker0").expect("the stage has tracker0");
    let poses: Vec<_> = take
        .samples
        .iter()
        .filter(|s| s.device.0 == tracker.index)
        .filter_map(|s| match &s.payload {
            Payload::Pose(p) => Some(p),
            _ => None,
        })
        .collect();
    assert!(!poses.is_empty());
    let mut with_tracker = 0;
    for f in &frames {
        for (name, v) in &f.trackers {
            assert_eq!(name, "tracker0");
            let [px, py, pz, qx, qy, qz, qw] = *v;
            let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "frame {}: |q| = {norm}", f.frame);
            // Back to our frame: position (x, z, y); quaternion (w, x, y, z) = (qw, -qx, -qz, -qy).
            let pos = [px, pz, py];
            let q = [qw, -qx, -qz, -qy];
            let found = poses.iter().any(|p| {
                let n = p.orientation_wxyz.iter().map(|c| c * c).sum::<f64>().sqrt();
                (0..3).all(|k| (pos[k] as f32).to_bits() == (p.position_m[k] as f32).to_bits())
                    && (0..4).all(|k| (q[k] - p.orientation_wxyz[k] / n).abs() < 1e-6)
            });
            assert!(found, "frame {}: tracker pose {v:?} is no recorded sample", f.frame);
        }
        with_tracker += usize::from(!f.trackers.is_empty());
    }
    println!("{with_tracker} of {} frames carried the tracker", frames.len());
    assert!(with_tracker * 10 >= frames.len() * 9, "{with_tracker} of {} frames with the tracker", frames.len());

    // The daemon's own figures.
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
    let vmc = s["streams"].as_array().unwrap().iter().find(|v| v["server"] == "vmc").expect("a vmc stream entry");
    println!("summary streams[vmc]: {vmc}");
    assert_eq!(vmc["frames_sent"].as_u64(), Some(take.frames.len() as u64), "one datagram per frame");
    assert_eq!(vmc["frames_dropped"].as_u64(), Some(0));
    let p50 = vmc["latency_p50_us"].as_f64().unwrap();
    let p99 = vmc["latency_p99_us"].as_f64().unwrap();
    println!("capture-to-send latency: p50 {p50:.0} us, p99 {p99:.0} us");
    assert!(p50 <= p99 && p99 < 100_000.0, "p50 {p50} p99 {p99}");
}

// The live skeleton: the daemon runs a simulated walk that starts in a T-pose, with `[skeleton]
// markerset = "mocapd-sim-41"`, labels and calibrates the subject live from the T-pose, and sends the
// solved skeleton every frame as `/VMC/Ext/Root/Pos` and `/VMC/Ext/Bone/Pos`. The root and the knee
// angles are compared with the simulator's truth at each frame's stage time.

/// Its own port, so it can run beside [`vmc_stream_matches_the_take`].
const SKELETON_PORT: &str = "39641";
/// The simulated stage of the skeleton test.
const SKELETON_SIM: &str = "seed = 5\nrate-hz = 120.0\nnoise-px = 0.3\nt-pose-s = 1.5\n";

/// Per frame that carried a skeleton: stage time, root position (VMC frame), bones (name -> px, py,
/// pz, qx, qy, qz, qw).
struct SkeletonFrame {
    stage_time: f64,
    root: [f64; 3],
    bones: Vec<(String, [f64; 7])>,
}

/// Root 5 mm RMS: the live solve has no range-of-motion trial, but the pelvis is fitted from its own
/// four markers (sub-millimetre) and IK keeps it there; 5 mm leaves room for the 0.3 px noise and a
/// regression hip pulling the pelvis a little. Knee flexion 3 deg RMS: the hinge angle is what a VMC
/// avatar's knee shows; the offline solve reaches 1.4 deg over all joints with a ROM trial.
#[test]
fn vmc_streams_the_live_skeleton() {
    let Some(py) = reference_python("pythonosc") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("stage.toml");
    std::fs::write(
        &config,
        format!(
            "[stage]\nkind = \"sim\"\n\n[sim]\n{SKELETON_SIM}\n[sim.tracker]\nenabled = false\n\n[skeleton]\nmarkerset = \"mocapd-sim-41\"\n"
        ),
    )
    .unwrap();
    let (mut rx, mut rx_out) = start_receiver(&py, SKELETON_PORT);
    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", "5", "--config"])
        .arg(&config)
        .args(["--stream", &format!("vmc=127.0.0.1:{SKELETON_PORT}")])
        .output()
        .unwrap();
    assert!(out.status.success(), "mocapd run failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut json = String::new();
    rx_out.read_to_string(&mut json).unwrap();
    assert!(rx.0.wait().unwrap().success());
    let got: Value = serde_json::from_str(json.trim()).unwrap();
    assert_eq!(got["unhandled"].as_u64(), Some(0));

    let mut frames: Vec<SkeletonFrame> = Vec::new();
    let mut all_frames = 0usize;
    let (mut time, mut root, mut bones) = (None, None, Vec::new());
    for p in got["packets"].as_array().unwrap() {
        for m in p["messages"].as_array().unwrap() {
            let m = m.as_array().unwrap();
            let args = &m[1..];
            match m[0].as_str().unwrap() {
                "/VMC/Ext/T" => time = Some(num(&args[0])),
                "/VMC/Ext/Root/Pos" => {
                    assert_eq!(args[0], "root");
                    root = Some([num(&args[1]), num(&args[2]), num(&args[3])]);
                }
                "/VMC/Ext/Bone/Pos" => {
                    let v: Vec<f64> = args[1..].iter().map(num).collect();
                    bones.push((args[0].as_str().unwrap().to_string(), v.try_into().unwrap()));
                }
                "/mocap/frame" => {
                    all_frames += 1;
                    if let (Some(t), Some(r)) = (time, root.take()) {
                        frames.push(SkeletonFrame { stage_time: t, root: r, bones: std::mem::take(&mut bones) });
                    }
                    bones.clear();
                }
                _ => {}
            }
        }
    }
    println!("{all_frames} frames received, {} with a skeleton", frames.len());
    // 5 s at 120 Hz; the skeleton starts once the T-pose is labelled and held 0.5 s (of 1.5 s).
    assert!(frames.len() * 10 >= all_frames * 7, "only {} of {all_frames} frames had a skeleton", frames.len());
    let stage = mocap_sim::Stage::new(toml::from_str(SKELETON_SIM).unwrap()).unwrap();
    let (mut sq_root, mut sq_knee, mut n) = (0.0, 0.0, 0usize);
    for f in &frames {
        let names: Vec<&str> = f.bones.iter().map(|(b, _)| b.as_str()).collect();
        assert_eq!(names.len(), 21, "humanoid bones: {names:?}");
        for must in ["Hips", "LeftUpperLeg", "LeftLowerLeg", "RightFoot", "Head", "LeftHand"] {
            assert!(names.contains(&must), "{must} missing");
        }
        // The stage time is the frame's float32; the truth at the same instant.
        let truth = stage.pose(f.stage_time);
        let pelvis = truth.joint_position(PELVIS);
        // VMC (x, y, z) = our (x, z, y).
        let ours = nalgebra::Point3::new(f.root[0], f.root[2], f.root[1]);
        sq_root += (ours - pelvis).norm_squared();
        for (bone, j) in [("LeftLowerLeg", L_KNEE), ("RightLowerLeg", R_KNEE)] {
            let (_, v) = f.bones.iter().find(|(b, _)| b == bone).unwrap();
            let angle = 2.0 * v[6].abs().min(1.0).acos();
            let parent = stage.performer().joints()[j].parent.unwrap();
            let true_angle =
                (truth.world_from_segment[parent].rotation.inverse() * truth.world_from_segment[j].rotation).angle();
            sq_knee += (angle - true_angle).powi(2);
        }
        n += 1;
    }
    let root_mm = (sq_root / n as f64).sqrt() * 1e3;
    let knee_deg = (sq_knee / (2 * n) as f64).sqrt().to_degrees();
    println!("live skeleton over VMC: root {root_mm:.2} mm RMS, knee flexion {knee_deg:.2} deg RMS over {n} frames");
    assert!(root_mm <= 5.0, "root {root_mm} mm RMS from the true pelvis");
    assert!(knee_deg <= 3.0, "knee flexion {knee_deg} deg RMS from truth");
}
