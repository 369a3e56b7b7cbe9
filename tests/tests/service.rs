//! The service (issue 7), end to end: the real `mocapd run` as a child process on the simulated stage,
//! driven over its control socket with the real `mocap ctl`, signalled like systemd signals it, with
//! devices pulled mid-take and the disk filled.
//!
//! Every figure is checked against what the simulator knows: a genlocked camera delivers tick k at
//! k / rate, so a device that lost nothing has consecutive sequence numbers (seq = tick), and a gap's
//! start and end are the fault's.
#![allow(clippy::unwrap_used, clippy::expect_used)]
// Metric samples compared exactly are counts and 0/1 gauges: integers, exact in f64.
#![allow(clippy::float_cmp)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mocap_drivers::time::monotonic_now;
use mocap_drivers::Payload;
use mocap_tests::binary;
use mocapd::take::TakeContents;
use rand::{Rng, SeedableRng};

/// A small stage: 4 cameras and the tracker keep each test light on a 2-core machine.
const STAGE: &str = r#"
[stage]
kind = "sim"
devices = ["sim:camera:0", "sim:camera:1", "sim:camera:2", "sim:camera:3", "sim:tracker:0"]

[sim]
seed = 7
cameras = 6
"#;

struct Daemon {
    child: Child,
    socket: PathBuf,
    stdout: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn signal(child: &Child, sig: &str) {
    let st = Command::new("kill").args([sig, &child.id().to_string()]).status().unwrap();
    assert!(st.success(), "kill {sig} failed");
}

/// Start `mocapd run` with `config` (written to DIR/mocapd.toml) and a control socket in DIR; waits
/// until the socket answers `status`.
fn start(dir: &Path, config: &str, extra: &[&str]) -> Daemon {
    start_in(dir, config, &dir.join("takes"), extra)
}

/// [`start`] with the takes in `takes`.
fn start_in(dir: &Path, config: &str, takes: &Path, extra: &[&str]) -> Daemon {
    let cfg = dir.join("mocapd.toml");
    std::fs::write(&cfg, config).unwrap();
    let socket = dir.join("control.sock");
    let mut child = Command::new(binary("mocapd"))
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .arg("--socket")
        .arg(&socket)
        .arg("--takes")
        .arg(takes)
        .arg("--summary-json")
        .arg(dir.join("summary.json"))
        .args(extra)
        .env("MOCAPD_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("stderr.log")).unwrap())
        .spawn()
        .unwrap();
    let stdout = BufReader::new(child.stdout.take().unwrap()).lines();
    let d = Daemon { child, socket, stdout };
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        if d.socket.exists() && ctl(&d, &["status", "--json"]).0 {
            return d;
        }
        assert!(Instant::now() < until, "the control socket never answered; stderr: {}", stderr(dir));
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stderr(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("stderr.log")).unwrap_or_default()
}

/// `mocap ctl --socket S ARGS`: (success, stdout, stderr).
fn ctl(d: &Daemon, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(binary("mocap")).arg("ctl").arg("--socket").arg(&d.socket).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ctl_json(d: &Daemon, args: &[&str]) -> serde_json::Value {
    let mut a = args.to_vec();
    a.push("--json");
    let (ok, out, err) = ctl(d, &a);
    assert!(ok, "mocap ctl {args:?} failed: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("mocap ctl {args:?} --json printed {out:?}: {e}"))
}

fn wait_exit(d: &mut Daemon, limit: Duration) -> (std::process::ExitStatus, Duration) {
    let t0 = Instant::now();
    loop {
        if let Some(st) = d.child.try_wait().unwrap() {
            return (st, t0.elapsed());
        }
        assert!(t0.elapsed() < limit + Duration::from_secs(10), "mocapd did not exit");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Sequence numbers of each device's samples in a take.
fn seqs(take: &TakeContents, device: u16) -> Vec<u64> {
    take.samples.iter().filter(|s| s.device.0 == device).map(|s| s.seq).collect()
}

fn device_index(take: &TakeContents, name: &str) -> u16 {
    take.meta.devices.iter().find(|d| d.info.name == name).map(|d| d.index).unwrap_or_else(|| panic!("no {name}"))
}

/// A camera that lost nothing delivered consecutive ticks.
fn assert_contiguous(take: &TakeContents, name: &str) {
    let s = seqs(take, device_index(take, name));
    assert!(s.len() > 10, "{name}: only {} samples", s.len());
    let gaps: Vec<(u64, u64)> = s.windows(2).filter(|w| w[1] != w[0] + 1).map(|w| (w[0], w[1])).collect();
    assert!(gaps.is_empty(), "{name} lost frames: gaps {gaps:?}");
}

#[test]
fn control_socket_starts_and_stops_takes_and_refuses_bad_names() {
    let tmp = tempfile::tempdir().unwrap();
    let d = start(tmp.path(), STAGE, &[]);
    let st = ctl_json(&d, &["status"]);
    assert!(st["version"].as_str().unwrap().starts_with("mocapd "));
    assert!(st["take"].is_null());
    // The devices come up streaming at their nominal rates.
    std::thread::sleep(Duration::from_millis(1500));
    let devs = ctl_json(&d, &["devices"]);
    let devs = devs.as_array().unwrap();
    assert_eq!(devs.len(), 5);
    for dev in devs {
        assert_eq!(dev["state"], "streaming", "{dev}");
        let nominal = if dev["class"] == "camera" { 120.0 } else { 240.0 };
        let rate = dev["rate_hz"].as_f64().unwrap();
        // Measured over about a second of arrivals: within 5 % of the nominal rate.
        assert!((rate - nominal).abs() < 0.05 * nominal, "{}: {rate} Hz", dev["name"]);
    }

    // Names that could leave the takes folder are refused, with the rule in the message.
    for bad in ["../x", "a/b", "..", &"x".repeat(65)] {
        let (ok, _, err) = ctl(&d, &["start", bad]);
        assert!(!ok, "start {bad:?} was accepted");
        assert!(err.contains("A-Z a-z 0-9"), "{bad:?}: {err}");
    }
    assert!(!tmp.path().join("x").exists());

    let started = ctl_json(&d, &["start", "walk_01", "--session", "s1"]);
    assert_eq!(started["name"], "walk_01");
    assert_eq!(started["recording"], true);
    // A second start while recording is a conflict.
    let (ok, _, err) = ctl(&d, &["start", "walk_02"]);
    assert!(!ok && err.contains("already recording"), "{err}");
    std::thread::sleep(Duration::from_millis(2000));
    let st = ctl_json(&d, &["status"]);
    assert_eq!(st["take"]["name"], "walk_01");
    let stopped = ctl_json(&d, &["stop"]);
    assert_eq!(stopped["recording"], false);
    let (ok, _, err) = ctl(&d, &["stop"]);
    assert!(!ok && err.contains("no take"), "{err}");
    // The same name again is refused: a take is never overwritten.
    let (ok, _, err) = ctl(&d, &["start", "walk_01", "--session", "s1"]);
    assert!(!ok && err.contains("already exists"), "{err}");

    let takes = ctl_json(&d, &["takes"]);
    let t = takes.as_array().unwrap().iter().find(|t| t["name"] == "walk_01").expect("walk_01 listed");
    assert_eq!(t["complete"], true);
    let dir = PathBuf::from(t["path"].as_str().unwrap());
    assert_eq!(dir, tmp.path().join("takes/s1/walk_01"));
    let take = TakeContents::read(&dir).unwrap();
    assert!(take.meta.complete);
    // About 2 s of frames at 120 Hz between start and stop (the control round trips add a little).
    let n = take.frames.len();
    assert!((200..=300).contains(&n), "{n} frames in a ~2 s take");
    for cam in ["cam0", "cam1", "cam2", "cam3"] {
        assert_contiguous(&take, cam);
    }
}

#[test]
fn sigterm_mid_take_closes_it_within_two_seconds() {
    let tmp = tempfile::tempdir().unwrap();
    let mut d = start(tmp.path(), STAGE, &["--record"]);
    let first = d.stdout.next().unwrap().unwrap();
    let dir = PathBuf::from(first.strip_prefix("recording take ").expect("first line names the take"));
    std::thread::sleep(Duration::from_secs(2));
    signal(&d.child, "-TERM");
    let (st, took) = wait_exit(&mut d, Duration::from_secs(2));
    assert!(st.success(), "exit status {st}; stderr: {}", stderr(tmp.path()));
    assert!(took < Duration::from_secs(2), "SIGTERM to exit took {took:?}");
    let take = TakeContents::read(&dir).unwrap();
    assert!(take.meta.complete, "take not closed cleanly");
    assert!(take.truncated.is_none());
    assert!(take.frames.len() >= 200, "{} frames", take.frames.len());
    assert!(!d.socket.exists(), "the control socket was left behind");
}

#[test]
fn sighup_adds_a_camera_without_dropping_frames_on_the_others_and_keeps_running_on_a_bad_file() {
    let tmp = tempfile::tempdir().unwrap();
    let mut d = start(tmp.path(), STAGE, &["--record"]);
    let first = d.stdout.next().unwrap().unwrap();
    let dir = PathBuf::from(first.strip_prefix("recording take ").expect("first line names the take"));
    std::thread::sleep(Duration::from_millis(1500));
    // A broken file: refused, the old configuration keeps running.
    std::fs::write(tmp.path().join("mocapd.toml"), "[stage]\nkind = \"sim\"\nbogus = 1\n").unwrap();
    signal(&d.child, "-HUP");
    std::thread::sleep(Duration::from_millis(500));
    assert!(d.child.try_wait().unwrap().is_none(), "a bad configuration stopped the daemon");
    assert!(stderr(tmp.path()).contains("reload refused"), "{}", stderr(tmp.path()));
    // Now a good one with cam4 added.
    let added = STAGE.replace("\"sim:camera:3\",", "\"sim:camera:3\", \"sim:camera:4\",");
    std::fs::write(tmp.path().join("mocapd.toml"), added).unwrap();
    signal(&d.child, "-HUP");
    std::thread::sleep(Duration::from_millis(2000));
    let devs = ctl_json(&d, &["devices"]);
    let cam4 = devs.as_array().unwrap().iter().find(|x| x["name"] == "cam4").expect("cam4 listed");
    assert_eq!(cam4["state"], "streaming");
    signal(&d.child, "-TERM");
    let (st, _) = wait_exit(&mut d, Duration::from_secs(2));
    assert!(st.success(), "{st}: {}", stderr(tmp.path()));
    let take = TakeContents::read(&dir).unwrap();
    for cam in ["cam0", "cam1", "cam2", "cam3"] {
        assert_contiguous(&take, cam);
    }
    // cam4 joined the take and the reconstruction: about 2 s of its frames, contiguous from its start.
    assert_contiguous(&take, "cam4");
    let n4 = seqs(&take, device_index(&take, "cam4")).len();
    assert!(n4 >= 180, "cam4: {n4} samples in ~2 s");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("summary.json")).unwrap()).unwrap();
    // At most one frame set given up at the reload moment (the pipeline thread opens cam4 while the
    // others' samples wait: one may then arrive after its set was emitted, counted as late); every raw
    // sample of the other cameras is in the take (assert_contiguous above).
    assert!(summary["frames_dropped"].as_u64().unwrap() <= 1, "{summary}");
    assert_eq!(summary["cameras"], 5);
    // Frames after the reload use all five cameras: points seen by cam4 (slot 4) in most of the last
    // second's frames. (Not only the very last frame: the set flushed at SIGTERM may lack a camera.)
    let tail = &take.frames[take.frames.len().saturating_sub(120)..];
    let with4 = tail.iter().filter(|f| f.points.iter().any(|p| p.camera_mask & (1 << 4) != 0)).count();
    assert!(with4 * 2 >= tail.len(), "cam4 contributed to {with4} of the last {} frames", tail.len());
}

#[test]
fn an_unplugged_camera_comes_back_within_a_second_and_its_gap_is_in_the_take() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = format!("{STAGE}\n[[sim.faults]]\ndevice = \"cam2\"\nkind = \"unplug\"\nat-s = 2.0\nfor-s = 2.0\n");
    let mut d = start(tmp.path(), &cfg, &["--record", "--duration", "6"]);
    let first = d.stdout.next().unwrap().unwrap();
    let dir = PathBuf::from(first.strip_prefix("recording take ").expect("first line names the take"));
    std::thread::sleep(Duration::from_millis(3000));
    let devs = ctl_json(&d, &["devices"]);
    let cam2 = devs.as_array().unwrap().iter().find(|x| x["name"] == "cam2").unwrap().clone();
    assert_eq!(cam2["state"], "lost", "{cam2}");
    let (st, _) = wait_exit(&mut d, Duration::from_secs(10));
    assert!(st.success(), "{}", stderr(tmp.path()));
    let take = TakeContents::read(&dir).unwrap();
    // The others lost nothing.
    for cam in ["cam0", "cam1", "cam3"] {
        assert_contiguous(&take, cam);
    }
    let tracker = seqs(&take, device_index(&take, "tracker0"));
    assert!(tracker.windows(2).all(|w| w[1] > w[0]), "tracker samples out of order");
    // cam2: ticks before 2.0 s, none in [2.0, 4.0), back within 1 s of 4.0 s.
    let rate = 120.0;
    let s = seqs(&take, device_index(&take, "cam2"));
    let before = s.iter().filter(|&&k| (k as f64) / rate < 2.0).count();
    let during = s.iter().filter(|&&k| (2.0..4.0).contains(&((k as f64) / rate))).count();
    let back = s.iter().map(|&k| k as f64 / rate).find(|&t| t >= 4.0).expect("cam2 never came back");
    assert!(before > 200, "{before}");
    assert_eq!(during, 0);
    assert!(back - 4.0 <= 1.0, "cam2 back {:.3} s after its return", back - 4.0);
    // The gap is in take.json, on the monotonic clock: lost at 2.0 s, back by 5.0 s.
    assert_eq!(take.meta.gaps.len(), 1, "{:?}", take.meta.gaps);
    let g = &take.meta.gaps[0];
    assert_eq!(g.device, "cam2");
    let t0 = take.meta.start_monotonic_ns;
    let from = (g.from_monotonic_ns - t0) as f64 * 1e-9;
    let to = (g.to_monotonic_ns.expect("gap closed") - t0) as f64 * 1e-9;
    assert!((from - 2.0).abs() < 0.05, "gap from {from:.3} s");
    assert!((4.0..=5.0).contains(&to), "gap to {to:.3} s");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("summary.json")).unwrap()).unwrap();
    let cam2 = summary["devices"].as_array().unwrap().iter().find(|x| x["name"] == "cam2").unwrap();
    assert_eq!(cam2["losses"], 1);
}

#[test]
fn kill_9_mid_take_twenty_times_loses_at_most_100_ms() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(20261214);
    let tmp = tempfile::tempdir().unwrap();
    for round in 0..20 {
        let sub = tmp.path().join(format!("r{round}"));
        std::fs::create_dir_all(&sub).unwrap();
        let mut child = Command::new(binary("mocapd"))
            .args(["run", "--record", "--takes"])
            .arg(sub.join("takes"))
            .arg("--config")
            .arg({
                let p = sub.join("mocapd.toml");
                std::fs::write(&p, STAGE).unwrap();
                p
            })
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(sub.join("stderr.log")).unwrap())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines.next().unwrap().unwrap();
        let dir = PathBuf::from(first.strip_prefix("recording take ").expect("first line names the take"));
        std::thread::sleep(Duration::from_millis(rng.gen_range(400..1200)));
        let killed_at = monotonic_now();
        child.kill().unwrap();
        child.wait().unwrap();
        let c3d = sub.join("t.c3d");
        let out = Command::new(binary("mocap")).arg("export").arg(&dir).arg("--c3d").arg(&c3d).output().unwrap();
        assert!(
            out.status.success(),
            "round {round}: export failed: {}; the daemon said: {}",
            String::from_utf8_lossy(&out.stderr),
            stderr(&sub)
        );
        let take = TakeContents::read(&dir).unwrap();
        let last = take.samples.iter().map(|s| s.host_time.0).max().expect("samples survived");
        let lost_ms = (killed_at.0 - last) as f64 * 1e-6;
        assert!(lost_ms <= 100.0, "round {round}: the last {lost_ms:.1} ms were lost");
        assert!(take.samples.iter().any(|s| matches!(s.payload, Payload::Pose(_))));
    }
}

#[test]
fn a_full_disk_closes_the_take_cleanly_and_the_daemon_keeps_running() {
    let Some(mnt) = mocap_tests::mount_small_tmpfs(4 << 20) else {
        assert!(std::env::var("CI").as_deref() != Ok("true"), "CI must be able to mount a tmpfs (root)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    // The guard: takes start with >= 2 MiB free and close below 1 MiB.
    let cfg = format!("{STAGE}\n[recording]\nmin-free-mb = 2\n");
    let mut d = start_in(tmp.path(), &cfg, mnt.path(), &[]);
    let started = ctl_json(&d, &["start", "fill"]);
    let dir = PathBuf::from(started["path"].as_str().unwrap());
    // Wait for the guard to close it (about 3 MiB of raw samples).
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let st = ctl_json(&d, &["status"]);
        if st["take"].is_null() {
            break;
        }
        assert!(Instant::now() < until, "the take never closed; status {st}");
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(d.child.try_wait().unwrap().is_none(), "the daemon stopped: {}", stderr(tmp.path()));
    assert!(stderr(tmp.path()).contains("nearly full"), "{}", stderr(tmp.path()));
    // A new take is refused while the disk is short, with the reason.
    let (ok, _, err) = ctl(&d, &["start", "again"]);
    assert!(!ok && err.contains("min-free-mb"), "{err}");
    // Everything recorded before is readable, and the take says why it ended.
    let take = TakeContents::read(&dir).unwrap();
    assert!(take.meta.error.as_deref().is_some_and(|e| e.contains("nearly full")), "{:?}", take.meta.error);
    assert!(take.frames.len() > 100, "{} frames", take.frames.len());
    let c3d = tmp.path().join("fill.c3d");
    let out = Command::new(binary("mocap")).arg("export").arg(&dir).arg("--c3d").arg(&c3d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    signal(&d.child, "-TERM");
    let (st, _) = wait_exit(&mut d, Duration::from_secs(2));
    assert!(st.success());
}

/// Resident memory of a process, bytes (`VmRSS` of /proc/PID/status).
fn rss_bytes(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|kb| kb.parse::<u64>().ok())
        .map(|kb| kb * 1024)
        .unwrap_or(0)
}

/// The soak (issue 7): ten minutes at twice the default rate (240 Hz, 8 cameras and the tracker), no
/// take (a take's recorder buffers grow with the file by design). Memory growth from minute 1 to the
/// end must stay under 1 MiB, and drops must be counted exactly: every tick the simulator produced is
/// either received or counted lost. `MOCAPD_SOAK_S` shortens it. Ignored by default (run with
/// `cargo test --release -p mocap-tests --test service -- --ignored soak`); figures in BENCHMARKS.md.
#[test]
#[ignore]
fn soak_ten_minutes_at_twice_the_rate() {
    let seconds: f64 = std::env::var("MOCAPD_SOAK_S").ok().and_then(|s| s.parse().ok()).unwrap_or(600.0);
    let tmp = tempfile::tempdir().unwrap();
    let cfg = "[stage]\nkind = \"sim\"\n[sim]\nseed = 3\nrate-hz = 240.0\n";
    let dur = format!("{seconds}");
    let mut d = start(tmp.path(), cfg, &["--duration", &dur]);
    let pid = d.child.id();
    let warm = (seconds / 10.0).min(60.0);
    std::thread::sleep(Duration::from_secs_f64(warm));
    let rss0 = rss_bytes(pid);
    let mut peak = rss0;
    let t0 = Instant::now();
    while d.child.try_wait().unwrap().is_none() {
        peak = peak.max(rss_bytes(pid));
        let last = rss_bytes(pid);
        if last > 0 {
            peak = peak.max(last);
        }
        std::thread::sleep(Duration::from_secs(1));
        if t0.elapsed().as_secs_f64() > seconds + 30.0 {
            panic!("the soak did not end");
        }
    }
    let (st, _) = wait_exit(&mut d, Duration::from_secs(5));
    assert!(st.success(), "{}", stderr(tmp.path()));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("summary.json")).unwrap()).unwrap();
    let growth = peak.saturating_sub(rss0);
    eprintln!(
        "soak {seconds} s at 240 Hz: RSS {:.1} MiB after {warm:.0} s, peak {:.1} MiB (growth {} KiB); frames {}, dropped {}, camera frames missing {}",
        rss0 as f64 / 1048576.0,
        peak as f64 / 1048576.0,
        growth / 1024,
        summary["frames"],
        summary["frames_dropped"],
        summary["camera_frames_missing"]
    );
    assert!(growth < 1 << 20, "memory grew by {growth} bytes");
    // Exact accounting: each camera's samples read + its queue drops = what it pushed, and every
    // frame set is complete or its missing cameras are counted.
    for dev in summary["devices"].as_array().unwrap() {
        let q = &dev["queue"];
        assert_eq!(dev["samples"], q["pushed"], "{dev}");
    }
    let frames = summary["frames"].as_u64().unwrap();
    let missing = summary["camera_frames_missing"].as_u64().unwrap();
    let cams = summary["cameras"].as_u64().unwrap();
    let cam_samples: u64 = summary["devices"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["name"].as_str().is_some_and(|n| n.starts_with("cam")))
        .map(|d| d["samples"].as_u64().unwrap() - d["queue"]["dropped"].as_u64().unwrap())
        .sum();
    let late = summary["core"]["late_samples"].as_u64().unwrap();
    let after = summary["camera_samples_after_end"].as_u64().unwrap();
    assert_eq!(frames * cams, cam_samples - late - after + missing, "camera frames not accounted for: {summary}");
}

/// Under systemd (`Type=notify`): the daemon tells the manager READY=1 once its devices stream,
/// STATUS= lines, WATCHDOG=1 from its loop at half of `WATCHDOG_USEC`, RELOADING=1 on SIGHUP and
/// STOPPING=1 on SIGTERM, over the datagram socket `NOTIFY_SOCKET` names; with `JOURNAL_STREAM` set its
/// log lines carry sd-daemon priority prefixes.
#[test]
fn systemd_notify_protocol_ready_watchdog_reload_stopping() {
    use std::os::unix::net::UnixDatagram;
    let tmp = tempfile::tempdir().unwrap();
    let sock_path = tmp.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let cfg = tmp.path().join("mocapd.toml");
    std::fs::write(&cfg, STAGE).unwrap();
    // journald passes the device and inode of the stream it connected to stderr; the daemon checks
    // they are its stderr's (sd-daemon(3)), so the test names the log file's.
    let log_file = std::fs::File::create(tmp.path().join("stderr.log")).unwrap();
    let journal_stream = {
        use std::os::unix::fs::MetadataExt;
        let m = log_file.metadata().unwrap();
        format!("{}:{}", m.dev(), m.ino())
    };
    let mut child = Command::new(binary("mocapd"))
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .arg("--takes")
        .arg(tmp.path().join("takes"))
        .env("NOTIFY_SOCKET", &sock_path)
        .env("WATCHDOG_USEC", "400000")
        .env("JOURNAL_STREAM", &journal_stream)
        .env("MOCAPD_LOG", "info")
        .stdout(Stdio::null())
        .stderr(log_file)
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut got: Vec<(Duration, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    let mut hup_sent = false;
    let mut term_sent = false;
    while t0.elapsed() < Duration::from_secs(15) {
        if let Ok(n) = sock.recv(&mut buf) {
            got.push((t0.elapsed(), String::from_utf8_lossy(&buf[..n]).into_owned()));
        }
        if !hup_sent && t0.elapsed() > Duration::from_secs(2) {
            signal(&child, "-HUP");
            hup_sent = true;
        }
        if !term_sent && t0.elapsed() > Duration::from_secs(3) {
            signal(&child, "-TERM");
            term_sent = true;
        }
        if term_sent && child.try_wait().unwrap().is_some() {
            break;
        }
    }
    let st = child.wait().unwrap();
    assert!(st.success(), "{}", stderr(tmp.path()));
    let has = |m: &str| got.iter().position(|(_, s)| s.lines().any(|l| l == m || l.starts_with(m)));
    let ready = has("READY=1").expect("no READY=1");
    let status = has("STATUS=").expect("no STATUS=");
    assert!(got[status].1.contains("cameras at"), "{}", got[status].1);
    let reloading = has("RELOADING=1").expect("no RELOADING=1 after SIGHUP");
    let stopping = has("STOPPING=1").expect("no STOPPING=1 after SIGTERM");
    assert!(ready < reloading && reloading < stopping, "{got:?}");
    // Watchdog pings every 200 ms (half of 400 ms) while running: about 15 in 3 s; at least 10.
    let pings: Vec<Duration> = got.iter().filter(|(_, s)| s == "WATCHDOG=1").map(|(t, _)| *t).collect();
    assert!(pings.len() >= 10, "{} watchdog pings: {got:?}", pings.len());
    let worst = pings.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!(worst < Duration::from_millis(400), "a watchdog gap of {worst:?} would have restarted the service");
    // Journal lines: every line begins with its priority.
    let log = stderr(tmp.path());
    assert!(log.lines().count() > 0);
    for l in log.lines() {
        assert!(l.starts_with('<') && l.as_bytes().get(2) == Some(&b'>'), "line without a priority: {l:?}");
    }
    assert!(log.lines().any(|l| l.starts_with("<6>")), "{log}");
}

/// With no guard (`min-free-mb = 0`) the disk really fills: the write fails with ENOSPC, the take is
/// closed with what was flushed, and the daemon keeps running and answering.
#[test]
fn a_write_error_from_a_really_full_disk_closes_the_take_and_loses_nothing_flushed() {
    let Some(mnt) = mocap_tests::mount_small_tmpfs(2 << 20) else {
        assert!(std::env::var("CI").as_deref() != Ok("true"), "CI must be able to mount a tmpfs (root)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let cfg = format!("{STAGE}\n[recording]\nmin-free-mb = 0\n");
    let mut d = start_in(tmp.path(), &cfg, mnt.path(), &[]);
    let started = ctl_json(&d, &["start", "enospc"]);
    let dir = PathBuf::from(started["path"].as_str().unwrap());
    let until = Instant::now() + Duration::from_secs(60);
    while !ctl_json(&d, &["status"])["take"].is_null() {
        assert!(Instant::now() < until, "the take never closed");
        std::thread::sleep(Duration::from_millis(200));
    }
    let log = stderr(tmp.path());
    assert!(log.contains("recording stopped"), "{log}");
    assert!(d.child.try_wait().unwrap().is_none(), "the daemon stopped: {log}");
    // The status keeps answering with the devices streaming.
    let st = ctl_json(&d, &["status"]);
    assert!(st["devices"].as_array().unwrap().iter().all(|x| x["state"] == "streaming"), "{st}");
    let take = TakeContents::read(&dir).unwrap();
    assert!(take.frames.len() > 50, "{} frames survived", take.frames.len());
    signal(&d.child, "-TERM");
    let (st, _) = wait_exit(&mut d, Duration::from_secs(2));
    assert!(st.success(), "{}", stderr(tmp.path()));
}

/// GET a path over HTTP/1.1 from a loopback address; the body.
fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    body.to_string()
}

/// The value of the first sample line starting with `prefix` (name and labels).
fn sample(text: &str, prefix: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no sample {prefix}"))
}

/// The metrics endpoint of the running daemon: what it counts agrees with the simulator (cameras at
/// 120 Hz, the tracker at 240 Hz, nothing dropped), histograms are consistent, and Prometheus's own
/// client library parses the whole exposition.
#[test]
fn metrics_endpoint_counts_what_the_stage_produces() {
    let tmp = tempfile::tempdir().unwrap();
    let addr = "127.0.0.1:39464";
    let cfg = format!("{STAGE}\n[metrics]\nlisten = \"{addr}\"\n");
    let mut d = start(tmp.path(), &cfg, &[]);
    ctl_json(&d, &["start", "m1"]);
    std::thread::sleep(Duration::from_millis(2000));
    let text = http_get(addr, "/metrics");
    let cam0 = sample(&text, "mocapd_device_samples_total{device=\"cam0\",class=\"camera\"}");
    let tracker = sample(&text, "mocapd_device_samples_total{device=\"tracker0\",class=\"pose-tracker\"}");
    // The tracker runs at 240 Hz on its own clock from its start, 0.2 s before the cameras' genlock
    // tick 0 (the stage's lead); the cameras at 120 Hz from tick 0. Within 10 % (the tracker's set-up
    // handshake costs it a few records).
    let expected = 240.0 * (cam0 / 120.0 + 0.2);
    assert!((tracker - expected).abs() < 0.1 * expected, "tracker {tracker} (expected {expected:.0}), cam0 {cam0}");
    let rate = sample(&text, "mocapd_device_rate_hz{device=\"cam0\"");
    assert!((rate - 120.0).abs() < 6.0, "cam0 at {rate} Hz");
    assert_eq!(sample(&text, "mocapd_device_drops_total{device=\"cam0\""), 0.0);
    assert_eq!(sample(&text, "mocapd_device_state{device=\"cam3\",state=\"streaming\"}"), 1.0);
    assert_eq!(sample(&text, "mocapd_take_recording"), 1.0);
    assert!(sample(&text, "mocapd_disk_free_bytes") > 0.0);
    // The pipeline histogram: +Inf bucket = count = frames so far (one observation per frame), and
    // half the frames within 10 ms of capture (the pipeline costs well under a millisecond).
    let count = sample(&text, "mocapd_pipeline_latency_seconds_count");
    let inf = sample(&text, "mocapd_pipeline_latency_seconds_bucket{le=\"+Inf\"}");
    let frames = sample(&text, "mocapd_frames_total");
    assert_eq!(count, inf);
    assert!((count - frames).abs() <= 2.0, "{count} observations, {frames} frames");
    // Every frame set has cam0's sample (nothing dropped): one frame per cam0 sample.
    assert!((frames - cam0).abs() <= 3.0, "{frames} frames, {cam0} cam0 samples");
    assert!(sample(&text, "mocapd_pipeline_latency_seconds_bucket{le=\"0.01\"}") >= 0.5 * count);
    // The processing histogram: one observation per frame, as the pipeline's; processing alone is
    // under the 8.3 ms frame period for most frames, or the daemon could not keep up at 120 Hz.
    let processed = sample(&text, "mocapd_processing_seconds_count");
    assert!((processed - count).abs() <= 2.0, "{processed} processed, {count} reconstructed");
    assert!(sample(&text, "mocapd_processing_seconds_bucket{le=\"0.01\"}") >= 0.9 * processed);
    if let Some(py) = mocap_tests::reference_python("prometheus_client") {
        let script = "import sys\nfrom prometheus_client.parser import text_string_to_metric_families as p\n\
                      print(sum(len(f.samples) for f in p(sys.stdin.read())))";
        let mut child =
            Command::new(py).args(["-c", script]).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
        use std::io::Write;
        child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "prometheus_client could not parse the exposition");
        let n: usize = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
        let ours = text.lines().filter(|l| !l.starts_with('#') && !l.is_empty()).count();
        assert_eq!(n, ours, "prometheus_client read {n} samples, we wrote {ours}");
    }
    signal(&d.child, "-TERM");
    let (st, _) = wait_exit(&mut d, Duration::from_secs(2));
    assert!(st.success());
}
