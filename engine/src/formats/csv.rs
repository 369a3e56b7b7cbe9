//! Trajectory CSV: one row per tracked point per frame ([`write_trajectories_csv`]); and the wide
//! labelled-marker CSV ([`write_markers_csv`]): one row per frame, three columns per marker.
//!
//! Header: `frame,time_s,track,label,x_m,y_m,z_m,residual_px,camera_mask,cameras`. Floats are
//! written with Rust's `Display` for `f64`, the shortest text that parses back to the same value
//! (never exponent notation; non-finite values as `NaN`, `inf`, `-inf`). Labels are quoted as
//! RFC 4180 says when they hold a comma, a quote or a line break.

use std::io::Write;

/// The header line (without the line break).
pub const TRAJECTORY_CSV_HEADER: &str = "frame,time_s,track,label,x_m,y_m,z_m,residual_px,camera_mask,cameras";

/// One point of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryRow {
    /// Frame number (genlock tick).
    pub frame: u64,
    /// Time of the frame, seconds from the start of the take.
    pub time_s: f64,
    /// Persistent track id of the point.
    pub track: u32,
    /// Label of the point (e.g. `T0001`, or a marker name).
    pub label: String,
    /// Position in the world frame, metres.
    pub xyz_m: [f64; 3],
    /// Reprojection residual, pixels.
    pub residual_px: f64,
    /// Bit c set = camera slot c contributed.
    pub camera_mask: u32,
    /// Number of cameras that contributed.
    pub cameras: u32,
}

/// Appends `label` to `line`, quoted if it needs to be.
fn push_field(line: &mut String, label: &str) {
    if label.contains([',', '"', '\n', '\r']) {
        line.push('"');
        line.push_str(&label.replace('"', "\"\""));
        line.push('"');
    } else {
        line.push_str(label);
    }
}

/// Writes the header line and one line per row (`\n` line ends).
pub fn write_trajectories_csv<W: Write>(
    mut out: W,
    rows: impl IntoIterator<Item = TrajectoryRow>,
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    writeln!(out, "{TRAJECTORY_CSV_HEADER}")?;
    let mut line = String::with_capacity(128);
    for r in rows {
        line.clear();
        // Writing to a String cannot fail.
        let _ = write!(line, "{},{},{},", r.frame, r.time_s, r.track);
        push_field(&mut line, &r.label);
        let [x, y, z] = r.xyz_m;
        let _ = writeln!(line, ",{x},{y},{z},{},{},{}", r.residual_px, r.camera_mask, r.cameras);
        out.write_all(line.as_bytes())?;
    }
    out.flush()
}

/// Writes labelled markers wide, one row per frame: header `frame,time_s,<label>_x,<label>_y,<label>_z,...`
/// (the coordinates in the input's units, which the caller names in `units` as a first comment line
/// `# units: mm, rate: 100 Hz`), empty cells where a marker is missing. `first_frame` numbers the
/// first row; time is `(frame - first_frame) / rate_hz`.
pub fn write_markers_csv<W: Write>(
    mut out: W,
    labels: &[String],
    units: &str,
    rate_hz: f64,
    first_frame: u64,
    frames: &[Vec<Option<[f64; 3]>>],
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    writeln!(out, "# units: {units}, rate: {rate_hz} Hz")?;
    let mut line = String::from("frame,time_s");
    for l in labels {
        for axis in ["x", "y", "z"] {
            line.push(',');
            push_field(&mut line, &format!("{l}_{axis}"));
        }
    }
    writeln!(out, "{line}")?;
    for (k, row) in frames.iter().enumerate() {
        line.clear();
        let t = if rate_hz > 0.0 { k as f64 / rate_hz } else { 0.0 };
        let _ = write!(line, "{},{t}", first_frame + k as u64);
        for m in 0..labels.len() {
            match row.get(m).copied().flatten() {
                Some([x, y, z]) => {
                    let _ = write!(line, ",{x},{y},{z}");
                }
                None => line.push_str(",,,"),
            }
        }
        line.push('\n');
        out.write_all(line.as_bytes())?;
    }
    out.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Splits a CSV line, honouring RFC 4180 quotes.
    fn split(line: &str) -> Vec<String> {
        let mut fields = vec![String::new()];
        let mut quoted = false;
        let mut chars = line.chars().peekable();
        while let Some(c) = chars.next() {
            match (c, quoted) {
                ('"', true) if chars.peek() == Some(&'"') => {
                    chars.next();
                    fields.last_mut().unwrap().push('"');
                }
                ('"', _) => quoted = !quoted,
                (',', false) => fields.push(String::new()),
                (c, _) => fields.last_mut().unwrap().push(c),
            }
        }
        fields
    }

    fn parse(text: &str) -> Vec<TrajectoryRow> {
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TRAJECTORY_CSV_HEADER));
        lines
            .map(|l| {
                let f = split(l);
                assert_eq!(f.len(), 10, "{l}");
                TrajectoryRow {
                    frame: f[0].parse().unwrap(),
                    time_s: f[1].parse().unwrap(),
                    track: f[2].parse().unwrap(),
                    label: f[3].clone(),
                    xyz_m: [f[4].parse().unwrap(), f[5].parse().unwrap(), f[6].parse().unwrap()],
                    residual_px: f[7].parse().unwrap(),
                    camera_mask: f[8].parse().unwrap(),
                    cameras: f[9].parse().unwrap(),
                }
            })
            .collect()
    }

    #[test]
    fn formats_csv_round_trips_exactly() {
        let rows: Vec<TrajectoryRow> = (0..200u64)
            .map(|i| {
                let t = i as f64 / 120.0;
                TrajectoryRow {
                    frame: i + 1_000_000,
                    time_s: t,
                    track: (i % 7) as u32,
                    label: match i % 4 {
                        0 => format!("T{:04}", i % 7),
                        1 => "LASI".to_string(),
                        2 => "a,b \"quoted\"".to_string(),
                        _ => String::new(),
                    },
                    xyz_m: [t.sin() * 1.234_567_891_234, -1e-9 * i as f64, 1e7 / (i as f64 + 3.0)],
                    residual_px: 0.1 + i as f64 * 1e-3,
                    camera_mask: (i as u32 * 37) & 0xFFFF,
                    cameras: (i % 12) as u32,
                }
            })
            .collect();
        let mut out = Vec::new();
        write_trajectories_csv(&mut out, rows.clone()).unwrap();
        let text = String::from_utf8(out).unwrap();
        let back = parse(&text);
        assert_eq!(back.len(), rows.len());
        for (a, b) in rows.iter().zip(&back) {
            assert_eq!(a.frame, b.frame);
            assert_eq!(a.time_s.to_bits(), b.time_s.to_bits());
            assert_eq!(a.track, b.track);
            assert_eq!(a.label, b.label);
            for k in 0..3 {
                assert_eq!(a.xyz_m[k].to_bits(), b.xyz_m[k].to_bits(), "row {} coordinate {k}", a.frame);
            }
            assert_eq!(a.residual_px.to_bits(), b.residual_px.to_bits());
            assert_eq!((a.camera_mask, a.cameras), (b.camera_mask, b.cameras));
        }
    }

    #[test]
    fn formats_csv_header_and_plain_layout() {
        let row = TrajectoryRow {
            frame: 3,
            time_s: 0.025,
            track: 12,
            label: "T0012".into(),
            xyz_m: [0.5, -1.25, 2.0],
            residual_px: 0.3,
            camera_mask: 0b1011,
            cameras: 3,
        };
        let mut out = Vec::new();
        write_trajectories_csv(&mut out, [row]).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            concat!(
                "frame,time_s,track,label,x_m,y_m,z_m,residual_px,camera_mask,cameras\n",
                "3,0.025,12,T0012,0.5,-1.25,2,0.3,11,3\n"
            )
        );
    }

    #[test]
    fn formats_csv_non_finite_values_parse_back() {
        let row = TrajectoryRow {
            frame: 0,
            time_s: 0.0,
            track: 0,
            label: "x".into(),
            xyz_m: [f64::NAN, f64::INFINITY, f64::NEG_INFINITY],
            residual_px: f64::NAN,
            camera_mask: 0,
            cameras: 0,
        };
        let mut out = Vec::new();
        write_trajectories_csv(&mut out, [row]).unwrap();
        let back = parse(&String::from_utf8(out).unwrap());
        assert!(back[0].xyz_m[0].is_nan() && back[0].residual_px.is_nan());
        assert!(back[0].xyz_m[1].is_infinite() && back[0].xyz_m[1] > 0.0);
        assert!(back[0].xyz_m[2].is_infinite() && back[0].xyz_m[2] < 0.0);
    }

    /// Wide CSV: header names every marker's three columns, missing markers are empty cells, values
    /// parse back exactly.
    #[test]
    fn markers_csv_is_wide_and_exact() {
        let labels = vec!["LASI".to_string(), "R,KNE".to_string()];
        let frames = vec![vec![Some([1.5, -2.25, 1e-3]), None], vec![None, Some([0.1, 0.2, 0.3])]];
        let mut out = Vec::new();
        write_markers_csv(&mut out, &labels, "mm", 100.0, 1, &frames).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "# units: mm, rate: 100 Hz");
        assert_eq!(split(lines[1]), ["frame", "time_s", "LASI_x", "LASI_y", "LASI_z", "R,KNE_x", "R,KNE_y", "R,KNE_z"]);
        assert_eq!(lines[2], "1,0,1.5,-2.25,0.001,,,");
        assert_eq!(lines[3], "2,0.01,,,,0.1,0.2,0.3");
    }
}
