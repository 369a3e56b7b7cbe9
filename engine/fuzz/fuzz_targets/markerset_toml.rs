//! Fuzz `MarkerSet::parse` and `Measurements::from_toml`: they must never panic, and a marker set
//! they accept must survive `to_toml` and a re-parse unchanged.
//!
//! Seed corpus: the shipped sets, e.g. `cargo +nightly fuzz run markerset_toml ../markersets`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap_engine::skeleton::centres::Measurements;
use mocap_engine::skeleton::markerset::MarkerSet;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = Measurements::from_toml(&text);
    let Ok(set) = MarkerSet::parse(&text) else { return };
    match MarkerSet::parse(&set.to_toml()) {
        Ok(back) => assert_eq!(back, set),
        Err(e) => panic!("re-parsing a written marker set failed: {e}"),
    }
});
