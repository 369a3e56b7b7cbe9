#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Cross-check of mocapd's C3D writer and reader against an independent reader, ezc3d.
//!
//! Runs `$MOCAPD_PYTHON tests/python/check_c3d.py FILE` (default interpreter `python3`; needs
//! `pip install ezc3d numpy`). Without the interpreter or ezc3d the tests print why and pass,
//! except under `CI=true`, where they fail. To run them locally:
//!
//! ```text
//! python3 -m venv /tmp/venv-ezc3d && /tmp/venv-ezc3d/bin/pip install ezc3d numpy
//! MOCAPD_PYTHON=/tmp/venv-ezc3d/bin/python cargo test -p mocap-tests --test c3d_ezc3d
//! ```
//!
//! ezc3d 1.7.2 swaps the two bytes of the residual/camera word (pyomeca/ezc3d#386): it reports
//! `residual = camera_mask x |POINT:SCALE|` and the camera mask from the residual byte. The checks
//! accept that reading or the standard one, but insist that every point agrees with the same one.

use std::path::{Path, PathBuf};

use mocap_tests::{python_script, reference_python};
use std::process::Command;

use mocap_engine::formats::c3d::{read_c3d, write_c3d, C3dEvent, C3dFile, C3dHeaderEvent, PointSample, Processor};
use serde_json::Value;

/// What ezc3d reads from `path`.
enum Ezc3d {
    Read(Value),
    /// ezc3d ran but rejected the file (exit status 4).
    Rejected(String),
    /// No interpreter or no ezc3d: the caller returns (the reason is printed already).
    Unavailable,
}

fn ezc3d(path: &Path, all_frames: bool) -> Ezc3d {
    // Skips (printing why) outside CI when ezc3d is missing; fails under CI=true.
    let Some(python) = reference_python("ezc3d") else { return Ezc3d::Unavailable };
    let script = python_script("check_c3d.py");
    let mut cmd = Command::new(&python);
    cmd.arg(&script).arg(path);
    if all_frames {
        cmd.arg("--all-frames");
    }
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    match out.status.code() {
        Some(0) => Ezc3d::Read(serde_json::from_slice(&out.stdout).expect("check_c3d.py prints JSON")),
        Some(4) => Ezc3d::Rejected(stderr),
        _ => panic!("{} {} {} failed ({}): {stderr}", python.display(), script.display(), path.display(), out.status),
    }
}

fn f64_of(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// 12 labelled points, 300 frames at 120 Hz, invalid points, residuals on the 0.01 mm step, camera
/// masks, and two analog channels at 240 Hz.
fn synthetic() -> C3dFile {
    let n_points = 12;
    let frames = (0..300usize)
        .map(|f| {
            (0..n_points)
                .map(|p| {
                    // Point 5 is never seen in the first frame; others drop out on a pattern.
                    if (f == 0 && p == 5) || (f * 7 + p * 13) % 17 == 0 {
                        return None;
                    }
                    let t = f as f32 / 120.0;
                    Some(PointSample {
                        xyz: [
                            1000.0 * (t + p as f32).sin() + 0.123,
                            -750.5 + 40.0 * p as f32 + 3.0 * t,
                            900.0 + 100.0 * (2.0 * t).cos() * p as f32,
                        ],
                        // k x 0.01 mm with k up to 249 (the writer picks the 0.01 step).
                        residual: ((f * 31 + p * 17) % 250) as f32 * 0.01,
                        // Differs from the residual byte, so the byte order is visible.
                        camera_mask: ((f + 5 * p) % 127 + 1) as u8,
                    })
                })
                .collect()
        })
        .collect();
    C3dFile {
        point_labels: (0..n_points).map(|p| format!("T{:04}", p + 1)).collect(),
        point_descriptions: (0..n_points).map(|p| format!("mocapd track {}", p + 1)).collect(),
        point_rate_hz: 120.0,
        point_units: "mm".into(),
        first_frame: 1,
        frames,
        analog_labels: vec!["SYNC".into(), "EMG1".into()],
        analog_rate_hz: 240.0,
        analog: (0..300).map(|f| (0..4).map(|i| (f * 4 + i) as f32 * 0.25 - 12.0).collect()).collect(),
        processor: Processor::Intel,
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
        events: vec![
            C3dEvent { label: "Foot Strike".into(), context: "Left".into(), time_s: 0.5 },
            C3dEvent { label: "Foot Off".into(), context: "Right".into(), time_s: 61.75 },
        ],
        header_events: vec![
            C3dHeaderEvent { label: "LHS".into(), time_s: 0.5, displayed: true },
            C3dHeaderEvent { label: "RTO".into(), time_s: 1.25, displayed: false },
        ],
        notes: Vec::new(),
        groups: Vec::new(),
    }
}

fn write_temp(dir: &tempfile::TempDir, name: &str, file: &C3dFile) -> PathBuf {
    let path = dir.path().join(name);
    let mut out = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    write_c3d(&mut out, file).unwrap();
    drop(out);
    path
}

/// Which byte of the 4th word ezc3d takes the residual from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Convention {
    /// Residual low byte, camera mask high byte: the C3D standard.
    Standard,
    /// Camera mask low byte, residual high byte: ezc3d 1.7.2 (pyomeca/ezc3d#386).
    Swapped,
}

#[test]
fn ezc3d_reads_what_mocapd_writes() {
    let file = synthetic();
    let dir = tempfile::tempdir().unwrap();
    let path = write_temp(&dir, "synthetic.c3d", &file);
    let got = match ezc3d(&path, true) {
        Ezc3d::Read(v) => v,
        Ezc3d::Rejected(why) => panic!("ezc3d rejects a file mocapd wrote: {why}"),
        Ezc3d::Unavailable => return,
    };

    assert_eq!(got["points"], 12);
    assert_eq!(got["frames"], 300);
    assert_eq!(got["first_frame"], 0, "ezc3d counts from 0: our 1-based frame 1");
    assert!((f64_of(&got["rate_hz"]) - 120.0).abs() < 1e-9);
    let labels: Vec<&str> = got["labels"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(labels, file.point_labels);
    assert_eq!(got["analog_channels"], 2);
    assert!((f64_of(&got["analog_rate_hz"]) - 240.0).abs() < 1e-9);
    assert_eq!(got["analog_labels"], serde_json::json!(["SYNC", "EMG1"]));
    let analog: Vec<f64> = got["analog_first_frame"].as_array().unwrap().iter().map(f64_of).collect();
    assert_eq!(analog.len(), 4);
    for (a, b) in analog.iter().zip(&file.analog[0]) {
        assert!((a - f64::from(*b)).abs() < 1e-6, "analog {a} vs {b}");
    }
    let step = f64_of(&got["point_scale"]).abs();
    assert!((step - 0.01).abs() < 1e-9, "POINT:SCALE {step}");
    // Events, both kinds: the header's slots and the EVENT group (TIMES as minutes, seconds).
    assert_eq!(got["header_events"]["labels"][0], "LHS ");
    assert_eq!(got["header_events"]["labels"][1], "RTO ");
    assert!((f64_of(&got["header_events"]["times"][1]) - 1.25).abs() < 1e-9);
    assert_eq!(got["event_labels"], serde_json::json!(["Foot Strike", "Foot Off"]));
    assert_eq!(got["event_contexts"], serde_json::json!(["Left", "Right"]));
    assert_eq!(got["event_times"], serde_json::json!([0.0, 0.5, 1.0, 1.75]));

    // The first-frame summary and the all-frames arrays agree.
    assert_eq!(got["first_frame_xyz"], got["xyz"][0]);
    assert!(got["first_frame_xyz"][5].is_null(), "point 5 is invalid in frame 1");
    assert!(f64_of(&got["residuals"][5]) < 0.0);

    let mut convention = None;
    let mut valid = 0;
    for (f, frame) in file.frames.iter().enumerate() {
        for (p, sample) in frame.iter().enumerate() {
            let xyz = &got["xyz"][f][p];
            let residual = f64_of(&got["all_residuals"][f][p]);
            let mask = got["all_camera_masks"][f][p].as_u64().unwrap();
            let Some(s) = sample else {
                assert!(xyz.is_null(), "frame {f} point {p}: invalid point read as {xyz}");
                assert!(residual < 0.0, "frame {f} point {p}: invalid point residual {residual}");
                continue;
            };
            valid += 1;
            for k in 0..3 {
                let c = f64_of(&xyz[k]);
                assert!((c - f64::from(s.xyz[k])).abs() < 1e-3, "frame {f} point {p}: {xyz} vs {:?}", s.xyz);
            }
            let k = (f64::from(s.residual) / step).round();
            let standard = (residual - k * step).abs() < 1e-6 && mask == u64::from(s.camera_mask);
            let swapped = (residual - f64::from(s.camera_mask) * step).abs() < 1e-6 && mask == (k as u64 & 0x7F);
            let this = match (standard, swapped) {
                (true, false) => Convention::Standard,
                (false, true) => Convention::Swapped,
                (true, true) => continue, // residual byte == mask: says nothing
                (false, false) => panic!(
                    "frame {f} point {p}: ezc3d residual {residual} mask {mask}, \
                     written residual {} (byte {k}) mask {}",
                    s.residual, s.camera_mask
                ),
            };
            assert_eq!(*convention.get_or_insert(this), this, "frame {f} point {p}: mixed byte orders");
        }
    }
    assert!(valid > 3000, "{valid} valid points");
    match convention {
        Some(Convention::Swapped) => eprintln!(
            "ezc3d reads residual and camera mask byte-swapped (pyomeca/ezc3d#386); positions and validity agree"
        ),
        Some(Convention::Standard) => eprintln!("ezc3d reads residual and camera mask in the standard byte order"),
        None => panic!("no point told the byte orders apart"),
    }

    // And our reader gives back exactly what was written.
    assert_eq!(read_c3d(&std::fs::read(&path).unwrap()).unwrap(), file);
}

#[test]
fn ezc3d_reads_past_frame_65535() {
    // 40000: POINT:FRAMES past the signed int16 range; 70000: past the header's u16 frame numbers.
    for n_frames in [40_000usize, 70_000] {
        let file = C3dFile {
            point_labels: vec!["T0001".into()],
            point_descriptions: vec![String::new()],
            point_rate_hz: 1000.0,
            frames: (0..n_frames)
                .map(|f| {
                    vec![(f % 1000 != 999).then_some(PointSample {
                        xyz: [f as f32 * 0.01, 1.0, 2.0],
                        residual: 0.5,
                        camera_mask: 3,
                    })]
                })
                .collect(),
            software: "mocapd test".into(),
            ..C3dFile::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let path = write_temp(&dir, "long.c3d", &file);
        let got = match ezc3d(&path, true) {
            Ezc3d::Read(v) => v,
            Ezc3d::Rejected(why) => panic!("ezc3d rejects a {n_frames}-frame file mocapd wrote: {why}"),
            Ezc3d::Unavailable => return,
        };
        assert_eq!(got["frames"], n_frames);
        for f in [0, 998, 999, 32_767, 32_768, 39_999, 65_534, 65_535, 65_536, n_frames - 1] {
            if f >= n_frames {
                continue;
            }
            let xyz = &got["xyz"][f][0];
            if f % 1000 == 999 {
                assert!(xyz.is_null(), "{n_frames} frames: frame {f}");
            } else {
                let x = f64_of(&xyz[0]);
                assert!((x - f64::from(f as f32 * 0.01)).abs() < 1e-3, "{n_frames} frames: frame {f}: {xyz}");
            }
        }
        assert_eq!(read_c3d(&std::fs::read(&path).unwrap()).unwrap(), file);
    }
}

#[test]
fn our_reader_agrees_with_ezc3d_on_the_reference_files() {
    let Some(dir) = mocap_engine::formats::require_reference_data() else { return };
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir.join("c3d"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("c3d")))
        .collect();
    paths.sort();
    let mut compared = Vec::new();
    for path in &paths {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        // The README: the readers disagree on sample20 (header only, no parameters), a must-not-crash
        // case; ezc3d rejects sample18 and sample22 ("format is not standard"), after ~20 s each.
        if ["sample20_", "sample18_", "sample22_"].iter().any(|p| name.starts_with(p)) {
            continue;
        }
        let ours = match read_c3d(&std::fs::read(path).unwrap()) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("{name}: not compared, our reader: {e}");
                continue;
            }
        };
        let got = match ezc3d(path, true) {
            Ezc3d::Read(v) => v,
            Ezc3d::Rejected(why) => {
                eprintln!("{name}: not compared, {why}");
                continue;
            }
            Ezc3d::Unavailable => return,
        };
        assert_eq!(got["points"], ours.point_labels.len(), "{name}: points");
        if ours.notes.is_empty() {
            assert_eq!(got["frames"], ours.frames.len(), "{name}: frames");
        } else {
            // A file whose declared frame count its data cannot hold (sample27_kyowadengyo): we read the
            // whole frames it holds but drop trailing frames of nothing but zero bytes (block padding);
            // ezc3d reads up to the end of the file, padding included (sample27: 145 against our 144).
            let theirs = got["frames"].as_u64().unwrap() as usize;
            assert!(ours.frames.len() <= theirs && theirs - ours.frames.len() <= 1, "{name}: frames {theirs} vs ours");
            eprintln!("{name}: tolerated ({}); ezc3d reads {theirs} frames", ours.notes.join("; "));
        }
        assert!((f64_of(&got["rate_hz"]) - f64::from(ours.point_rate_hz)).abs() < 1e-3, "{name}: rate");
        let labels: Vec<&str> = got["labels"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        let n = labels.len().min(ours.point_labels.len());
        assert_eq!(labels[..n], ours.point_labels[..n], "{name}: labels");
        assert_eq!(got["analog_channels"], ours.analog_labels.len(), "{name}: analog channels");
        if !ours.analog_labels.is_empty() {
            assert!((f64_of(&got["analog_rate_hz"]) - f64::from(ours.analog_rate_hz)).abs() < 1e-3, "{name}");
            let theirs: Vec<f64> = got["analog_first_frame"].as_array().unwrap().iter().map(f64_of).collect();
            assert_eq!(theirs.len(), ours.analog[0].len(), "{name}: analog values per frame");
            for (i, (a, b)) in theirs.iter().zip(&ours.analog[0]).enumerate() {
                let b = f64::from(*b);
                assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "{name}: analog value {i}: ezc3d {a}, ours {b}");
            }
        }
        // Every frame: validity and coordinates (6e-5 relative: ezc3d converts integer files through
        // float32 scale products in another order than ours; real disagreements are whole units).
        let mut points_compared = 0usize;
        for (f, frame) in ours.frames.iter().enumerate() {
            for (p, sample) in frame.iter().enumerate() {
                let theirs = &got["xyz"][f][p];
                match sample {
                    None => assert!(theirs.is_null(), "{name}: frame {f} point {p} invalid for us, {theirs} for ezc3d"),
                    Some(s) => {
                        assert!(
                            !theirs.is_null(),
                            "{name}: frame {f} point {p} valid for us ({:?}), invalid for ezc3d",
                            s.xyz
                        );
                        for k in 0..3 {
                            let (a, b) = (f64_of(&theirs[k]), f64::from(s.xyz[k]));
                            assert!(
                                (a - b).abs() <= 6e-5 * a.abs().max(1.0),
                                "{name}: frame {f} point {p}: {theirs} vs {:?}",
                                s.xyz
                            );
                        }
                        points_compared += 1;
                    }
                }
            }
        }
        // Every analog sample of every frame (the same 1e-4 as the first frame's).
        if !ours.analog_labels.is_empty() {
            for (f, values) in ours.analog.iter().enumerate() {
                let theirs = got["all_analog"][f].as_array().unwrap();
                assert_eq!(theirs.len(), values.len(), "{name}: frame {f} analog values");
                for (i, (a, b)) in theirs.iter().map(f64_of).zip(values).enumerate() {
                    let b = f64::from(*b);
                    assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "{name}: frame {f} analog {i}: {a} vs {b}");
                }
            }
        }
        // Header events: ezc3d lists all 18 slots; ours are the declared ones, which must match its first.
        let times: Vec<f64> = got["header_events"]["times"].as_array().unwrap().iter().map(f64_of).collect();
        let labels: Vec<&str> =
            got["header_events"]["labels"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().trim()).collect();
        for (i, e) in ours.header_events.iter().enumerate() {
            assert_eq!(labels.get(i).copied(), Some(e.label.as_str()), "{name}: header event {i}");
            assert!((times[i] - f64::from(e.time_s)).abs() < 1e-6, "{name}: header event {i} time");
        }
        // EVENT group: labels, contexts, and minutes * 60 + seconds.
        let event_labels: Vec<&str> =
            got["event_labels"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().trim()).collect();
        let event_times: Vec<f64> = got["event_times"].as_array().unwrap().iter().map(f64_of).collect();
        for (i, e) in ours.events.iter().enumerate() {
            assert_eq!(event_labels.get(i).copied(), Some(e.label.as_str()), "{name}: event {i}");
            let t = event_times[2 * i] * 60.0 + event_times[2 * i + 1];
            assert!((t - e.time_s).abs() < 1e-6, "{name}: event {i} at {t} vs {}", e.time_s);
        }
        eprintln!(
            "{name}: {} frames, {points_compared} points, {} analog frames, {} header events, {} events agree",
            ours.frames.len(),
            if ours.analog_labels.is_empty() { 0 } else { ours.analog.len() },
            ours.header_events.len(),
            ours.events.len()
        );
        compared.push(name);
    }
    eprintln!("ours and ezc3d agree on {} reference files: {compared:?}", compared.len());
    assert!(compared.len() >= 10, "only {} files compared", compared.len());
}
