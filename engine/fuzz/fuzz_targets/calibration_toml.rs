//! Fuzz `Calibration::from_toml`: it must never panic, and what it reads must write and re-read to
//! the same file (the writer's text is a fixed point after one round).
//!
//! Seed corpus: calibration files written by mocapd (a take folder's `calibration.toml`), e.g.
//! `cargo +nightly fuzz run calibration_toml corpus/calibration_toml`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap_engine::camera::calibration::Calibration;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let Ok(cal) = Calibration::from_toml(&text) else { return };
    let written = cal.to_toml();
    let back = match Calibration::from_toml(&written) {
        Ok(back) => back,
        Err(e) => panic!("re-reading a written calibration failed: {e}\n{written}"),
    };
    assert_eq!(back.cameras.len(), cal.cameras.len());
    // Compared as text: NaN principal points would make a `PartialEq` comparison fail spuriously.
    assert_eq!(back.to_toml(), written, "the written calibration does not read back to itself");
});
