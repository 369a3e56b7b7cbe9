//! `mocap inspect FILE [--json]`: what a motion file (C3D, BVH, ASF, AMC, TRC), a calibration file
//! (mocapd or aniposelib TOML, OpenCV YAML/XML: `format` "calibration", with `cameras`) or a take holds. The JSON keys are a contract: `format`,
//! `frames`, `rate_hz`, `points`, `labels`, `units`, `analog_channels`, `analog_rate_hz`, `events`,
//! `joints` (skeleton formats), `processor` (C3D). Keys that do not apply to a format are null.

use std::path::Path;

use mocap_engine::formats::c3d::{read_c3d, Processor};
use serde::Serialize;

/// What `mocap inspect` reports.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Inspection {
    /// `c3d`, `bvh`, `asf`, `amc`, `trc`, or `take`.
    pub format: String,
    /// Frames.
    pub frames: Option<u64>,
    /// Frame rate, Hz.
    pub rate_hz: Option<f64>,
    /// Points (markers).
    pub points: Option<u64>,
    /// Point labels.
    pub labels: Option<Vec<String>>,
    /// Point or length units.
    pub units: Option<String>,
    /// Analog channels.
    pub analog_channels: Option<u64>,
    /// Analog rate, Hz.
    pub analog_rate_hz: Option<f64>,
    /// Events (C3D), as `CONTEXT LABEL @ T s`: the EVENT group's, then the header's (marked
    /// `(header)`); empty where the format has none.
    pub events: Option<Vec<String>>,
    /// Joint names (skeleton formats).
    pub joints: Option<Vec<String>>,
    /// C3D processor type: `intel`, `dec`, `mips`.
    pub processor: Option<String>,
    /// Calibration files (`format` "calibration"): the file's own format (`mocapd`, `anipose`,
    /// `opencv-yaml`, `opencv-xml`).
    pub calibration_format: Option<String>,
    /// Calibration files: every camera.
    pub cameras: Option<Vec<CameraInfo>>,
    /// What the reader tolerated in a malformed file (C3D), one sentence each.
    pub notes: Option<Vec<String>>,
}

/// One camera of a calibration file.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CameraInfo {
    /// Name.
    pub name: String,
    /// Sensor size, px.
    pub width: u32,
    /// Sensor height, px.
    pub height: u32,
    /// The lens (`fx`, `fy`, `cx`, `cy`, `dist`).
    #[serde(flatten)]
    pub lens: crate::calibrate::LensFigures,
    /// Camera centre in the world, m.
    pub centre_m: [f64; 3],
}

/// Errors of `mocap inspect`.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The path.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file is malformed.
    #[error("{path}: {detail}")]
    Parse {
        /// The path.
        path: String,
        /// What is wrong.
        detail: String,
    },
    /// The extension names no format mocapd reads.
    #[error(
        "{0}: unknown format (expected .c3d, .bvh, .asf, .amc, .trc, a calibration .toml/.yml/.xml, or a take folder)"
    )]
    Unknown(String),
}

/// Inspect a file (by extension) or a take folder.
pub fn inspect(path: &Path) -> Result<Inspection, InspectError> {
    let name = path.display().to_string();
    if path.is_dir() {
        let take = crate::take::TakeContents::read(path)
            .map_err(|e| InspectError::Parse { path: name.clone(), detail: e.to_string() })?;
        let labels = crate::export::columns_of(&take).names;
        return Ok(Inspection {
            format: "take".into(),
            frames: Some(take.frames.len() as u64),
            rate_hz: Some(take.meta.frame_rate_hz),
            points: Some(labels.len() as u64),
            labels: Some(labels),
            units: Some("m".into()),
            events: Some(Vec::new()),
            ..Inspection::default()
        });
    }
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default();
    let bytes = std::fs::read(path).map_err(|source| InspectError::Read { path: name.clone(), source })?;
    let parse = |detail: String| InspectError::Parse { path: name.clone(), detail };
    match ext.as_str() {
        "c3d" => {
            let f = read_c3d(&bytes).map_err(|e| parse(e.to_string()))?;
            Ok(Inspection {
                format: "c3d".into(),
                frames: Some(f.frames.len() as u64),
                rate_hz: Some(f64::from(f.point_rate_hz)),
                points: Some(f.point_labels.len() as u64),
                labels: Some(f.point_labels.iter().map(|l| l.trim().to_string()).collect()),
                units: Some(f.point_units.trim().to_string()),
                analog_channels: Some(f.analog_labels.len() as u64),
                analog_rate_hz: Some(f64::from(f.analog_rate_hz)),
                events: Some(
                    f.events
                        .iter()
                        .map(|e| {
                            let name: Vec<&str> =
                                [e.context.as_str(), e.label.as_str()].into_iter().filter(|s| !s.is_empty()).collect();
                            format!("{} @ {:.3} s", name.join(" "), e.time_s)
                        })
                        .chain(f.header_events.iter().map(|e| format!("{} @ {:.3} s (header)", e.label, e.time_s)))
                        .collect(),
                ),
                joints: None,
                processor: Some(
                    match f.processor {
                        Processor::Intel => "intel",
                        Processor::Dec => "dec",
                        Processor::Mips => "mips",
                    }
                    .into(),
                ),
                notes: Some(f.notes.clone()),
                ..Inspection::default()
            })
        }
        "bvh" | "asf" | "amc" | "trc" => {
            let text = String::from_utf8_lossy(&bytes);
            match ext.as_str() {
                "bvh" => {
                    let b = mocap_engine::formats::bvh::read_bvh(&text).map_err(|e| parse(e.to_string()))?;
                    Ok(Inspection {
                        format: "bvh".into(),
                        frames: Some(b.frames.len() as u64),
                        rate_hz: (b.frame_time_s > 0.0).then(|| 1.0 / b.frame_time_s),
                        joints: Some(b.joints.iter().map(|j| j.name.clone()).collect()),
                        ..Inspection::default()
                    })
                }
                "asf" => {
                    let a = mocap_engine::formats::asf_amc::read_asf(&text).map_err(|e| parse(e.to_string()))?;
                    let mut joints = vec!["root".to_string()];
                    joints.extend(a.bones.iter().map(|b| b.name.clone()));
                    Ok(Inspection {
                        format: "asf".into(),
                        units: Some(format!(
                            "length {} (inches x length), angles {}",
                            a.units.length,
                            if a.units.angle_deg { "deg" } else { "rad" }
                        )),
                        joints: Some(joints),
                        ..Inspection::default()
                    })
                }
                "amc" => {
                    let a = mocap_engine::formats::asf_amc::read_amc(&text).map_err(|e| parse(e.to_string()))?;
                    let mut joints: Vec<String> =
                        a.frames.first().map(|f| f.values.iter().map(|(n, _)| n.clone()).collect()).unwrap_or_default();
                    joints.dedup();
                    Ok(Inspection {
                        format: "amc".into(),
                        frames: Some(a.frames.len() as u64),
                        units: Some(if a.degrees { "deg" } else { "rad" }.into()),
                        joints: Some(joints),
                        ..Inspection::default()
                    })
                }
                _ => {
                    let t = mocap_engine::formats::trc::read_trc(&text).map_err(|e| parse(e.to_string()))?;
                    Ok(Inspection {
                        format: "trc".into(),
                        frames: Some(t.frames.len() as u64),
                        rate_hz: Some(t.rate_hz),
                        points: Some(t.labels.len() as u64),
                        labels: Some(t.labels.clone()),
                        units: Some(t.units.clone()),
                        ..Inspection::default()
                    })
                }
            }
        }
        "toml" | "yml" | "yaml" | "xml" => {
            use crate::calibrate::{read_calibration, CalFormat};
            let format = CalFormat::detect(path, Some(&String::from_utf8_lossy(&bytes)));
            let cal = read_calibration(path, format).map_err(|e| parse(e.to_string()))?;
            let cameras: Vec<CameraInfo> = cal
                .cameras
                .iter()
                .map(|c| {
                    let centre = c.center();
                    CameraInfo {
                        name: c.name.clone(),
                        width: c.width,
                        height: c.height,
                        lens: crate::calibrate::LensFigures::of(&c.intrinsics, &c.distortion),
                        centre_m: [centre.x, centre.y, centre.z],
                    }
                })
                .collect();
            let format_name = match format {
                Some(CalFormat::Anipose) => "anipose",
                Some(CalFormat::OpencvYaml) => "opencv-yaml",
                Some(CalFormat::OpencvXml) => "opencv-xml",
                _ => "mocapd",
            };
            Ok(Inspection {
                format: "calibration".into(),
                units: Some("m".into()),
                calibration_format: Some(format_name.into()),
                cameras: Some(cameras),
                ..Inspection::default()
            })
        }
        _ => Err(InspectError::Unknown(name)),
    }
}

/// The human form of an inspection.
pub fn describe(i: &Inspection) -> String {
    let mut s = format!("format: {}\n", i.format);
    let opt = |v: Option<String>| v.unwrap_or_else(|| "-".into());
    s += &format!("frames: {}\n", opt(i.frames.map(|v| v.to_string())));
    s += &format!("rate: {} Hz\n", opt(i.rate_hz.map(|v| v.to_string())));
    if let Some(p) = i.points {
        s += &format!("points: {p} ({})\n", opt(i.units.clone()));
    }
    if let Some(l) = &i.labels {
        let shown: Vec<&str> = l.iter().take(12).map(String::as_str).collect();
        s += &format!("labels: {}{}\n", shown.join(" "), if l.len() > 12 { " ..." } else { "" });
    }
    if let (Some(n), Some(r)) = (i.analog_channels, i.analog_rate_hz) {
        s += &format!("analog: {n} channels at {r} Hz\n");
    }
    if let Some(j) = &i.joints {
        s += &format!("joints: {} ({})\n", j.len(), j.iter().take(8).cloned().collect::<Vec<_>>().join(" "));
    }
    if let Some(p) = &i.processor {
        s += &format!("processor: {p}\n");
    }
    for n in i.notes.iter().flatten() {
        s += &format!("note: {n}\n");
    }
    if let Some(cams) = &i.cameras {
        s += &format!("calibration: {} ({} cameras)\n", opt(i.calibration_format.clone()), cams.len());
        for c in cams {
            s += &format!(
                "  {:<8} {}x{}  fx {:.2} fy {:.2} cx {:.2} cy {:.2}  k1 {:.4}  centre ({:.3}, {:.3}, {:.3}) m\n",
                c.name,
                c.width,
                c.height,
                c.lens.fx,
                c.lens.fy,
                c.lens.cx,
                c.lens.cy,
                c.lens.dist[0],
                c.centre_m[0],
                c.centre_m[1],
                c.centre_m[2]
            );
        }
    }
    s
}
