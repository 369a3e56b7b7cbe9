//! File formats: what mocapd exports and what it can read back.
//!
//! - [`c3d`]: C3D motion-capture files (the biomechanics exchange format): a writer (Intel, float
//!   points, millimetres) and a bounds-checked reader that never panics on malformed input.
//! - [`csv`]: per-frame trajectory rows as CSV, with floats that round-trip exactly.
//!
//! Both work on byte slices and `io::Write`; opening files is the caller's job.
//!
//! [`reference_data_dir`] and [`require_reference_data`] find the shared folder of real third-party
//! test files (`../shared/data`, described in its README) for the tests of this crate and others.

pub mod acclaim_bvh;
pub mod asf_amc;
pub mod bvh;
pub mod c3d;
pub mod csv;
pub mod trc;

use std::path::PathBuf;

/// Environment variable that overrides where the reference data folder is.
pub const REFERENCE_DATA_ENV: &str = "MOCAPD_REFERENCE_DATA";

/// Where the reference data folder should be: `$MOCAPD_REFERENCE_DATA` if set, else
/// `<workspace>/../shared/data` (resolved from this crate's source directory at build time).
pub fn reference_data_candidate() -> PathBuf {
    match std::env::var_os(REFERENCE_DATA_ENV) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")),
    }
}

/// The folder of real reference files (C3D, BVH, calibration sets, ...) used by tests, if it exists:
/// `$MOCAPD_REFERENCE_DATA`, else `<workspace>/../shared/data`. `None` when that folder is absent.
pub fn reference_data_dir() -> Option<PathBuf> {
    let dir = reference_data_candidate();
    dir.is_dir().then_some(dir)
}

/// For tests that need the reference data: the folder, or `None` after printing
/// "reference data not found at ...; skipping" so the test can return early.
///
/// # Panics
///
/// When the folder is absent and the environment variable `CI` is `"true"`: continuous integration
/// must not silently skip real-data tests.
pub fn require_reference_data() -> Option<PathBuf> {
    if let Some(dir) = reference_data_dir() {
        return Some(dir);
    }
    let missing = reference_data_candidate();
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "reference data not found at {}; CI=true requires it (set {REFERENCE_DATA_ENV} to the shared data folder)",
            missing.display()
        );
    }
    eprintln!("reference data not found at {}; skipping", missing.display());
    None
}

/// The one deterministic generator of the format tests' synthetic data and fuzz loops (xorshift64*).
#[cfg(test)]
pub(crate) struct XorShift(pub(crate) u64);

#[cfg(test)]
impl XorShift {
    /// The next 64 random bits.
    pub(crate) fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in `0..n` (0 for n = 0).
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    /// Uniform in `[0, 1)`.
    pub(crate) fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A reference BVH file of `../shared/data/bvh/` read, or `None` (said why) when the data is absent.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) fn reference_bvh(name: &str) -> Option<bvh::Bvh> {
    let dir = require_reference_data()?;
    Some(bvh::read_bvh(&std::fs::read_to_string(dir.join("bvh").join(name)).unwrap()).unwrap())
}

/// The files of the reference data's `folder` whose extension is `ext` (any case), sorted; empty
/// when the data is absent.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) fn reference_paths(folder: &str, ext: &str) -> Vec<PathBuf> {
    let Some(dir) = require_reference_data() else { return Vec::new() };
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir.join(folder))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case(ext)))
        .collect();
    paths.sort();
    paths
}

/// Every reference BVH file, `(file name, motion)`, sorted by name; empty when the data is absent.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) fn reference_bvhs() -> Vec<(String, bvh::Bvh)> {
    reference_paths("bvh", "bvh")
        .into_iter()
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, bvh::read_bvh(&std::fs::read_to_string(&p).unwrap()).unwrap())
        })
        .collect()
}
