//! Fuzz the OpenCV FileStorage XML reader: it must never panic; a camera it finds must write (XML and
//! YAML) and read back with the same intrinsics and distortion, bit for bit.
//!
//! Seed corpus: `stereo_calib.xml` of the shared reference data plus files written by
//! `write_camera(.., Format::Xml)`, e.g.
//! `cargo +nightly fuzz run opencv_xml ../../../shared/data/calib/opencv_samples_data`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap_engine::calib::opencv_storage::{camera_from_storage, read_camera, read_xml, write_camera, Format};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let Ok(storage) = read_xml(&text) else { return };
    // The generic accessors must not panic either.
    for e in &storage.entries {
        let _ = e.node.strings();
        let _ = e.node.as_mat().map(|m| m.at(m.rows.saturating_sub(1), m.cols.saturating_sub(1)));
    }
    let Ok(cam) = camera_from_storage(&storage, "fuzz", Some((640, 480))) else { return };
    for format in [Format::Xml, Format::Yaml] {
        let written = write_camera(&cam, format);
        let back = match read_camera(&written, "written") {
            Ok(back) => back,
            Err(e) => panic!("re-reading a written camera failed: {e}\n{written}"),
        };
        assert_eq!(back.intrinsics, cam.intrinsics);
        assert_eq!(back.distortion, cam.distortion);
        assert_eq!(back.name, cam.name);
    }
});
