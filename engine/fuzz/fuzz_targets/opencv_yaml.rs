//! Fuzz the OpenCV FileStorage YAML reader: it must never panic; a camera it finds must write (YAML
//! and XML) and read back with the same intrinsics and distortion, bit for bit.
//!
//! Seed corpus: `left_intrinsics.yml` of the shared reference data, e.g.
//! `cargo +nightly fuzz run opencv_yaml ../../../shared/data/calib/opencv_samples_data`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap_engine::calib::opencv_storage::{
    camera_from_storage, read_camera, read_stereo, read_yaml, stereo_from_storage, write_camera, write_stereo,
    Format,
};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let Ok(storage) = read_yaml(&text) else { return };
    if let Ok(cam) = camera_from_storage(&storage, "fuzz", Some((640, 480))) {
        for format in [Format::Yaml, Format::Xml] {
            let written = write_camera(&cam, format);
            let back = match read_camera(&written, "written") {
                Ok(back) => back,
                Err(e) => panic!("re-reading a written camera failed: {e}\n{written}"),
            };
            assert_eq!(back.intrinsics, cam.intrinsics);
            assert_eq!(back.distortion, cam.distortion);
            assert_eq!((back.width, back.height), (cam.width, cam.height));
            assert_eq!(back.name, cam.name);
        }
    }
    if let Ok(pair) = stereo_from_storage(&storage, "fuzz", Some((640, 480))) {
        let written = write_stereo(&pair, Format::Yaml);
        match read_stereo(&written, "written") {
            Ok(back) => assert_eq!(back.right.intrinsics, pair.right.intrinsics),
            Err(e) => panic!("re-reading a written stereo pair failed: {e}\n{written}"),
        }
    }
});
