//! `mocap convert IN OUT`, by extension. C3D to TRC (OpenSim), C3D to CSV (wide: one row per frame,
//! `<label>_x,_y,_z` per marker, in the file's units) and C3D to C3D (any C3D the reader takes,
//! rewritten as Intel float: the "DEC to Intel" case once the DEC reader lands); skeleton motions
//! between BVH and Acclaim ASF/AMC, both ways (an `.amc` output writes its `.asf` beside it; see
//! [`crate::motion_io`]). Other pairs say so plainly.

use std::path::Path;

use mocap_engine::formats::c3d::{read_c3d, write_c3d, Processor};
use mocap_engine::formats::csv::write_markers_csv;
use mocap_engine::formats::trc::write_trc_named;

/// Errors of `mocap convert`.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    /// Reading the input failed.
    #[error("cannot read {path}: {detail}")]
    Read {
        /// The input.
        path: String,
        /// Why.
        detail: String,
    },
    /// Writing the output failed.
    #[error("cannot write {path}: {detail}")]
    Write {
        /// The output.
        path: String,
        /// Why.
        detail: String,
    },
    /// The pair of formats is not converted (yet).
    #[error("converting .{from} to .{to} is not supported (supported: c3d -> trc, c3d -> csv, c3d -> c3d, and between bvh, amc (+ asf) and asf)")]
    Unsupported {
        /// Input extension.
        from: String,
        /// Output extension.
        to: String,
    },
}

fn ext(p: &Path) -> String {
    p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default()
}

/// Options of `mocap convert`.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConvertOptions<'a> {
    /// The skeleton of an AMC input (default: the `.asf` beside it).
    pub asf: Option<&'a Path>,
    /// The frame rate of an AMC input (default 120 Hz, CMU's).
    pub rate_hz: Option<f64>,
}

/// Convert `input` to `output`; returns the number of frames written.
pub fn convert(input: &Path, output: &Path) -> Result<usize, ConvertError> {
    convert_with(input, output, ConvertOptions::default())
}

/// [`convert`] with options.
pub fn convert_with(input: &Path, output: &Path, options: ConvertOptions<'_>) -> Result<usize, ConvertError> {
    let (from, to) = (ext(input), ext(output));
    let read_err = |detail: String| ConvertError::Read { path: input.display().to_string(), detail };
    let write_err = |detail: String| ConvertError::Write { path: output.display().to_string(), detail };
    match (from.as_str(), to.as_str()) {
        ("c3d", "trc") | ("c3d", "csv") | ("c3d", "c3d") => {
            let bytes = std::fs::read(input).map_err(|e| read_err(e.to_string()))?;
            let mut file = read_c3d(&bytes).map_err(|e| read_err(e.to_string()))?;
            let mut out: Vec<u8> = Vec::new();
            if to == "trc" || to == "csv" {
                let labels: Vec<String> = file.point_labels.iter().map(|l| l.trim().to_string()).collect();
                let frames: Vec<Vec<Option<[f64; 3]>>> = file
                    .frames
                    .iter()
                    .map(|row| {
                        row.iter()
                            .map(|p| p.map(|s| [f64::from(s.xyz[0]), f64::from(s.xyz[1]), f64::from(s.xyz[2])]))
                            .collect()
                    })
                    .collect();
                let name = output.file_name().and_then(|n| n.to_str()).unwrap_or("out.trc");
                if to == "csv" {
                    write_markers_csv(
                        &mut out,
                        &labels,
                        file.point_units.trim(),
                        f64::from(file.point_rate_hz),
                        u64::from(file.first_frame),
                        &frames,
                    )
                    .map_err(|e| write_err(e.to_string()))?;
                } else {
                    write_trc_named(
                        &mut out,
                        name,
                        f64::from(file.point_rate_hz),
                        file.point_units.trim(),
                        &labels,
                        &frames,
                        file.first_frame,
                    )
                    .map_err(|e| write_err(e.to_string()))?;
                }
            } else {
                file.processor = Processor::Intel;
                write_c3d(&mut out, &file).map_err(|e| write_err(e.to_string()))?;
            }
            let tmp = output.with_extension("partial");
            std::fs::write(&tmp, &out).map_err(|e| write_err(e.to_string()))?;
            std::fs::rename(&tmp, output).map_err(|e| write_err(e.to_string()))?;
            Ok(file.frames.len())
        }
        ("bvh" | "amc" | "asf", "bvh" | "amc" | "asf") => {
            let bvh = crate::motion_io::read_motion_with(input, options.asf, options.rate_hz).map_err(read_err)?;
            crate::motion_io::write_motion(output, &bvh).map_err(write_err)?;
            Ok(bvh.frames.len())
        }
        _ => Err(ConvertError::Unsupported { from, to }),
    }
}
