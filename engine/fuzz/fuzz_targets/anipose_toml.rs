//! Fuzz aniposelib's calibration TOML reader: it must never panic, and what it reads must write and
//! read back with the same number of cameras and the same intrinsics and distortion.
//!
//! Seed corpus: the aniposelib calibration of the shared reference data, e.g.
//! `cargo +nightly fuzz run anipose_toml ../../../shared/data/calib/aniposelib_mouse-outdoor_12cam`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap_engine::calib::anipose::{parse_calibration_toml, write_calibration_toml};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let Ok(cal) = parse_calibration_toml(&text) else { return };
    let written = write_calibration_toml(&cal);
    let back = match parse_calibration_toml(&written) {
        Ok(back) => back,
        Err(e) => panic!("re-reading a written calibration failed: {e}\n{written}"),
    };
    assert_eq!(back.cameras.len(), cal.cameras.len());
    for (a, b) in cal.cameras.iter().zip(&back.cameras) {
        assert_eq!(a.name, b.name);
        assert_eq!((a.width, a.height), (b.width, b.height));
        assert_eq!(a.intrinsics, b.intrinsics);
        assert_eq!(a.distortion, b.distortion);
    }
});
