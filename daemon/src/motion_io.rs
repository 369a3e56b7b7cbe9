//! Reading and writing the skeleton motions that `mocap edit`, `retarget`, `blend`, `graph` and
//! `convert` work on. Every motion is handled as a [`Bvh`]; the format is chosen by the file's
//! extension: `.bvh`, or Acclaim `.amc` (with its `.asf` skeleton) and `.asf` (a skeleton alone, one
//! rest-pose frame), converted by [`mocap_engine::formats::acclaim_bvh`].

use std::path::{Path, PathBuf};

use mocap_engine::formats::acclaim_bvh::{asf_amc_to_bvh, bvh_to_asf_amc};
use mocap_engine::formats::asf_amc::{read_amc, read_asf, write_amc, write_asf, Amc, AmcFrame};
use mocap_engine::formats::bvh::{read_bvh, write_bvh, Bvh};

/// Decimals written for BVH channel values (1e-6 degrees / length units: far below any capture's noise).
pub const DECIMALS: usize = 6;

/// The frame rate given to AMC motions, which carry none: the CMU database's 120 Hz.
pub const AMC_DEFAULT_RATE_HZ: f64 = 120.0;

/// Read a skeleton motion: `.bvh`, `.amc` (its skeleton the `.asf` beside it whose name starts the
/// AMC's, see [`find_asf`]) or `.asf` (the skeleton in its rest pose, one frame).
pub fn read_motion(path: &Path) -> Result<Bvh, String> {
    read_motion_with(path, None, None)
}

/// [`read_motion`] with the AMC's skeleton and frame rate given (`None`: the `.asf` beside it, and
/// [`AMC_DEFAULT_RATE_HZ`]).
pub fn read_motion_with(path: &Path, asf: Option<&Path>, amc_rate_hz: Option<f64>) -> Result<Bvh, String> {
    let ext = extension(path);
    let rate = amc_rate_hz.unwrap_or(AMC_DEFAULT_RATE_HZ);
    if !(rate.is_finite() && rate > 0.0) {
        return Err(format!("the AMC frame rate must be a positive number of Hz (got {rate})"));
    }
    match ext.as_str() {
        "bvh" => read_bvh(&read_text(path)?).map_err(|e| format!("{}: {e}", path.display())),
        "amc" | "asf" => {
            let (asf_path, amc) = if ext == "asf" {
                let rest = Amc { fully_specified: false, degrees: true, frames: vec![AmcFrame::default()] };
                (path.to_path_buf(), rest)
            } else {
                let asf_path = match asf {
                    Some(p) => p.to_path_buf(),
                    None => find_asf(path)?,
                };
                (asf_path, read_amc(&read_text(path)?).map_err(|e| format!("{}: {e}", path.display()))?)
            };
            let skeleton = read_asf(&read_text(&asf_path)?).map_err(|e| format!("{}: {e}", asf_path.display()))?;
            asf_amc_to_bvh(&skeleton, &amc, 1.0 / rate)
                .map_err(|e| format!("{} with {}: {e}", path.display(), asf_path.display()))
        }
        _ => Err(format!("{}: a skeleton motion must be .bvh, .amc or .asf (got `.{ext}`)", path.display())),
    }
}

/// Write a skeleton motion by extension: `.bvh`; `.amc` (and its skeleton as the `.asf` of the same
/// name beside it); `.asf` (the skeleton alone). Each file is written whole or not at all (a temporary
/// file beside it, renamed into place). Returns the files written.
pub fn write_motion(path: &Path, bvh: &Bvh) -> Result<Vec<PathBuf>, String> {
    let ext = extension(path);
    match ext.as_str() {
        "bvh" => {
            let mut bytes = Vec::new();
            write_bvh(&mut bytes, bvh, DECIMALS).map_err(|e| format!("cannot encode BVH: {e}"))?;
            write_atomically(path, &bytes)?;
            Ok(vec![path.to_path_buf()])
        }
        "amc" | "asf" => {
            let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let (asf, amc) = bvh_to_asf_amc(bvh, &name).map_err(|e| format!("cannot convert to ASF/AMC: {e}"))?;
            let asf_path = path.with_extension("asf");
            let mut bytes = Vec::new();
            write_asf(&mut bytes, &asf).map_err(|e| format!("cannot encode ASF: {e}"))?;
            let mut written = Vec::new();
            if ext == "amc" {
                let mut motion = Vec::new();
                write_amc(&mut motion, &amc).map_err(|e| format!("cannot encode AMC: {e}"))?;
                write_atomically(path, &motion)?;
                written.push(path.to_path_buf());
            }
            write_atomically(&asf_path, &bytes)?;
            written.push(asf_path);
            Ok(written)
        }
        _ => Err(format!("{}: the output must be .bvh, .amc or .asf (got `.{ext}`)", path.display())),
    }
}

/// The `.asf` beside an `.amc` whose file name is the longest prefix of the AMC's (`02.asf` for
/// `02_01.amc`, the CMU naming).
pub fn find_asf(amc: &Path) -> Result<PathBuf, String> {
    let dir = amc.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let stem = amc.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
    let mut best: Option<(usize, PathBuf)> = None;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.extension().and_then(|x| x.to_str()).is_some_and(|x| x.eq_ignore_ascii_case("asf")) {
                let s = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
                if stem.starts_with(&s) && best.as_ref().is_none_or(|(n, _)| s.len() > *n) {
                    best = Some((s.len(), p));
                }
            }
        }
    }
    best.map(|(_, p)| p).ok_or_else(|| {
        format!("{}: no .asf skeleton beside it whose name starts its name: give --asf FILE", amc.display())
    })
}

/// Write `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial"));
    std::fs::write(&tmp, bytes).map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot write {}: {e}", path.display())
    })
}

fn read_text(path: &Path) -> Result<String, String> {
    std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))
}

fn extension(path: &Path) -> String {
    path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}
