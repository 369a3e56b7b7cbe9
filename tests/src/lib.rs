//! Helpers for mocapd's end-to-end tests: where the built binaries are, and the Python reference
//! readers.

use std::path::PathBuf;
use std::process::Command;

/// Path of a workspace binary (`mocapd`, `mocap`) of the same profile as the running test, building it
/// first if it is missing (`cargo test --workspace` builds it through the daemon's own CLI tests).
pub fn binary(name: &str) -> PathBuf {
    if let Some(p) = std::env::var_os(format!("MOCAPD_BIN_{}", name.to_uppercase())) {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let profile_dir = exe.parent().and_then(|p| p.parent()).map(PathBuf::from).unwrap_or_default();
    let bin = profile_dir.join(name);
    if !bin.exists() {
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "-p", "mocapd", "--bins"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status();
        assert!(status.is_ok_and(|s| s.success()), "could not build {name}");
    }
    bin
}

/// The Python interpreter that has the reference readers (`MOCAPD_PYTHON`, set by scripts/test), if it
/// can import `module`. Outside CI a missing reader skips the check (the caller prints why); under
/// `CI=true` it is a failure.
pub fn reference_python(module: &str) -> Option<PathBuf> {
    let py = std::env::var_os("MOCAPD_PYTHON").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("python3"));
    let ok = Command::new(&py).args(["-c", &format!("import {module}")]).output().is_ok_and(|o| o.status.success());
    if ok {
        return Some(py);
    }
    let msg = format!("{} cannot import {module}: run scripts/setup (or set MOCAPD_PYTHON)", py.display());
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{msg}; under CI=true this check may not be skipped");
    }
    eprintln!("skipping reference check: {msg}");
    None
}

/// A script in tests/python.
pub fn python_script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python").join(name)
}

/// Record a take with the real daemon: `mocapd run --duration SECONDS --record` with `config_toml`
/// written to `DIR/NAME.toml`, takes under `DIR/takes-NAME`; returns the take folder. Panics (the test
/// fails) with the daemon's stderr when the run fails.
pub fn record_take(dir: &std::path::Path, name: &str, config_toml: &str, seconds: &str) -> PathBuf {
    let config = dir.join(format!("{name}.toml"));
    if let Err(e) = std::fs::write(&config, config_toml) {
        panic!("cannot write {}: {e}", config.display());
    }
    let takes = dir.join(format!("takes-{name}"));
    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", seconds, "--record", "--config"])
        .arg(&config)
        .arg("--takes")
        .arg(&takes)
        .output()
        .unwrap_or_else(|e| panic!("cannot run mocapd: {e}"));
    assert!(out.status.success(), "mocapd run ({name}): {}", String::from_utf8_lossy(&out.stderr));
    let first = |d: &std::path::Path| -> PathBuf {
        std::fs::read_dir(d)
            .ok()
            .and_then(|mut it| it.next())
            .and_then(Result::ok)
            .map(|e| e.path())
            .unwrap_or_else(|| panic!("{} is empty", d.display()))
    };
    first(&first(&takes))
}

/// A tmpfs of a fixed size mounted on a fresh temporary folder (see [`mount_small_tmpfs`]); unmounted
/// (and the folder removed) on drop.
pub struct TmpfsMount {
    dir: tempfile::TempDir,
    bytes: u64,
}

impl TmpfsMount {
    /// The mount point.
    pub fn path(&self) -> &std::path::Path {
        self.dir.path()
    }

    /// The size asked for, bytes.
    pub fn size_bytes(&self) -> u64 {
        self.bytes
    }
}

impl Drop for TmpfsMount {
    fn drop(&mut self) {
        // Lazy unmount: a daemon under test may still hold a file open while the test unwinds.
        let _ = Command::new("umount").arg("-l").arg(self.dir.path()).status();
    }
}

/// Mount a tmpfs of `bytes` (rounded up to whole pages by the kernel) on a new temporary folder, to
/// test what happens when a disk fills. `None`, with the reason printed, when the test does not run as
/// root or `mount` fails (a container without CAP_SYS_ADMIN).
pub fn mount_small_tmpfs(bytes: u64) -> Option<TmpfsMount> {
    use std::os::unix::fs::MetadataExt;
    // /proc/self belongs to the process's effective user.
    if std::fs::metadata("/proc/self").map(|m| m.uid()).unwrap_or(u32::MAX) != 0 {
        eprintln!("skipping tmpfs check: mounting a tmpfs needs root");
        return None;
    }
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("skipping tmpfs check: cannot make a temporary folder: {e}");
            return None;
        }
    };
    let out = Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={bytes},mode=0755"), "mocapd-test"])
        .arg(dir.path())
        .output();
    match out {
        Ok(o) if o.status.success() => Some(TmpfsMount { dir, bytes }),
        Ok(o) => {
            eprintln!("skipping tmpfs check: mount failed: {}", String::from_utf8_lossy(&o.stderr).trim());
            None
        }
        Err(e) => {
            eprintln!("skipping tmpfs check: cannot run mount: {e}");
            None
        }
    }
}

/// The truth marker nearest to `p` and its distance, m (`None` for no markers).
pub fn nearest_marker(p: &nalgebra::Point3<f64>, markers: &[nalgebra::Point3<f64>]) -> Option<(usize, f64)> {
    markers.iter().enumerate().map(|(k, q)| (k, (p - q).norm())).min_by(|a, b| a.1.total_cmp(&b.1))
}

/// Per reconstructed point, the truth marker it images: the nearest one within `max_m` (points
/// farther from every marker are ghosts or biased, and map to none).
pub fn true_markers(
    points: &[nalgebra::Point3<f64>],
    markers: &[nalgebra::Point3<f64>],
    max_m: f64,
) -> Vec<Option<usize>> {
    points.iter().map(|p| nearest_marker(p, markers).filter(|(_, d)| *d <= max_m).map(|(k, _)| k)).collect()
}

/// The simulator's marker set as a labelling template: its T-pose marker positions with the point
/// on the floor under the pelvis as origin, segments from `MarkerDef::segment`.
pub fn sim_template(perf: &mocap_sim::performer::Performer) -> mocap_engine::track::label::LabelTemplate {
    let pose = perf.t_pose();
    let pelvis = pose.joint_position(mocap_sim::performer::PELVIS);
    let origin = nalgebra::Vector3::new(pelvis.x, pelvis.y, 0.0);
    mocap_engine::track::label::LabelTemplate {
        names: perf.markers().iter().map(|m| m.name.to_string()).collect(),
        segments: perf.markers().iter().map(|m| m.segment).collect(),
        positions_m: perf.marker_positions(&pose).iter().map(|p| p.coords - origin).collect(),
    }
}

/// Watches this machine for stalls while a real-time test runs: a thread that asks to wake every
/// millisecond and records each wake-up later than [`StallWatch::THRESHOLD`]. A virtual machine
/// whose host deschedules it, or a core taken by other work, stalls every process on it, the daemon
/// under test too; a real-time guarantee (no frame dropped) can only be asked of a run the machine
/// did not stall. Drop or [`StallWatch::stop`] ends the thread.
pub struct StallWatch {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Vec<std::time::Duration>>>,
}

impl StallWatch {
    /// A wake-up this much later than asked counts as a stall.
    pub const THRESHOLD: std::time::Duration = std::time::Duration::from_millis(15);

    /// Start watching.
    pub fn start() -> StallWatch {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut stalls = Vec::new();
            let period = std::time::Duration::from_millis(1);
            let mut last = std::time::Instant::now();
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(period);
                let now = std::time::Instant::now();
                let late = now.duration_since(last).saturating_sub(period);
                if late >= Self::THRESHOLD {
                    stalls.push(late);
                }
                last = now;
            }
            stalls
        });
        StallWatch { stop, thread: Some(thread) }
    }

    /// Stop watching; the stalls seen (how late each wake-up was), in order.
    pub fn stop(mut self) -> Vec<std::time::Duration> {
        self.finish()
    }

    fn finish(&mut self) -> Vec<std::time::Duration> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.take().and_then(|t| t.join().ok()).unwrap_or_default()
    }
}

impl Drop for StallWatch {
    fn drop(&mut self) {
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::StallWatch;

    /// A child shell stops this process for 60 ms (SIGSTOP, then SIGCONT), as a host that
    /// deschedules the VM stops everything on it: the watch sees one stall of about that length.
    #[test]
    fn a_stopped_process_is_seen_as_a_stall() {
        let watch = StallWatch::start();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let status = std::process::Command::new("sh")
            .arg("-c")
            .arg(format!("kill -STOP {0}; sleep 0.06; kill -CONT {0}", std::process::id()))
            .status();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let stalls = watch.stop();
        assert!(status.as_ref().is_ok_and(|s| s.success()), "{status:?}");
        println!("stalls: {stalls:?}");
        assert!(stalls.iter().any(|d| d.as_millis() >= 40), "{stalls:?}");
    }
}
