//! Active markers on the simulated stage (`[sim.active-markers]`): LEDs that blink an identity code
//! in step with the genlock, as [`mocap_engine::track::active`] decodes them.
//!
//! The active markers are the stage's markers named in [`ActiveMarkersConfig::markers`] (empty: every
//! marker of the stage, the scenario's and the rigid props', in [`crate::Stage::marker_names`] order).
//! The `k`-th active marker carries code id `k` of the [`CodeBook`] of `code-length` frames (the
//! engine's defaults otherwise), so its LED is on at genlock tick `tick` when bit `tick mod L` of word
//! `k` is set. In a tick where its LED is off the marker emits no blob in any camera
//! ([`crate::MarkerStatus::Dark`]); it still occludes nothing (markers never do) and its centre stays in
//! the truth ([`crate::TruthFrame::markers`]), while [`crate::TruthFrame::seen_by`] has no camera for
//! it. The blobs' truth ([`crate::SimCameraFrame::truth`]) is unchanged: each names its marker.
//!
//! The LEDs follow the genlock tick, so active markers need genlocked cameras that send centroids:
//! [`crate::StageConfig::validate`] refuses them with `free-running` cameras or `camera-output =
//! "images"`.

use mocap_engine::track::active::{CodeBook, CodeBookParams, DEFAULT_CODE_LENGTH};
use serde::{Deserialize, Serialize};

use crate::config::SimError;

/// `[sim.active-markers]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct ActiveMarkersConfig {
    /// Whether the markers blink their codes.
    pub enabled: bool,
    /// Code length, frames (allowed 8..=24; the code book has to hold an id per active marker: 166
    /// at 18 frames, 75 at 16).
    pub code_length: u32,
    /// The active markers' names, in code-id order; empty = every marker of the stage.
    pub markers: Vec<String>,
}

impl Default for ActiveMarkersConfig {
    fn default() -> Self {
        Self { enabled: false, code_length: DEFAULT_CODE_LENGTH, markers: Vec::new() }
    }
}

impl ActiveMarkersConfig {
    /// Range checks that need no marker names (the code length).
    pub fn validate(&self) -> Result<(), SimError> {
        if !(mocap_engine::track::active::MIN_CODE_LENGTH..=mocap_engine::track::active::MAX_CODE_LENGTH)
            .contains(&self.code_length)
        {
            return Err(SimError::Config {
                key: "active-markers.code-length",
                value: self.code_length.to_string(),
                allowed: "allowed 8..=24 frames".into(),
            });
        }
        Ok(())
    }
}

/// The stage's active markers: which marker carries which code.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActiveMarkers {
    book: CodeBook,
    /// Per stage marker, its code id (`None`: a passive marker).
    code_of: Vec<Option<u32>>,
    /// Per code id, the stage marker.
    marker_of: Vec<usize>,
    /// Per code id, the marker's name.
    names: Vec<String>,
}

impl ActiveMarkers {
    /// The active markers of a stage whose markers are `marker_names`; `None` when not enabled. Fails
    /// on an unknown or repeated name, or more active markers than the code book has ids.
    pub fn new(config: &ActiveMarkersConfig, marker_names: &[String]) -> Result<Option<Self>, SimError> {
        if !config.enabled {
            return Ok(None);
        }
        config.validate()?;
        let book = CodeBook::new(CodeBookParams::with_length(config.code_length)).map_err(|e| SimError::Config {
            key: "active-markers.code-length",
            value: config.code_length.to_string(),
            allowed: e.to_string(),
        })?;
        let marker_of: Vec<usize> = if config.markers.is_empty() {
            (0..marker_names.len()).collect()
        } else {
            let mut out: Vec<usize> = Vec::with_capacity(config.markers.len());
            for name in &config.markers {
                let Some(m) = marker_names.iter().position(|n| n == name) else {
                    return Err(SimError::Config {
                        key: "active-markers.markers",
                        value: format!("{name:?}"),
                        allowed: format!("allowed: the stage's markers ({})", marker_names.join(", ")),
                    });
                };
                if out.contains(&m) {
                    return Err(SimError::Config {
                        key: "active-markers.markers",
                        value: format!("{name:?}"),
                        allowed: "each marker once".into(),
                    });
                }
                out.push(m);
            }
            out
        };
        if marker_of.len() > book.len() {
            return Err(SimError::Config {
                key: "active-markers.code-length",
                value: config.code_length.to_string(),
                allowed: format!(
                    "a {}-frame code has {} ids, {} markers are active: use a longer code (18 frames: 166 ids)",
                    config.code_length,
                    book.len(),
                    marker_of.len()
                ),
            });
        }
        let mut code_of = vec![None; marker_names.len()];
        for (id, &m) in marker_of.iter().enumerate() {
            if let Some(slot) = code_of.get_mut(m) {
                *slot = Some(id as u32);
            }
        }
        let names = marker_of.iter().map(|&m| marker_names.get(m).cloned().unwrap_or_default()).collect();
        Ok(Some(Self { book, code_of, marker_of, names }))
    }

    /// The code book.
    pub fn book(&self) -> &CodeBook {
        &self.book
    }

    /// Stage marker `marker`'s code id (`None`: passive, or no such marker).
    pub fn code_of(&self, marker: usize) -> Option<u32> {
        self.code_of.get(marker).copied().flatten()
    }

    /// The stage marker carrying code `id`.
    pub fn marker_of(&self, id: u32) -> Option<usize> {
        self.marker_of.get(id as usize).copied()
    }

    /// The active markers' names, in code-id order (what the daemon's `[active-markers] names`
    /// defaults to on the simulated stage).
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Whether stage marker `marker` shows at tick `tick` (passive markers always do).
    pub fn lit(&self, marker: usize, tick: u64) -> bool {
        match self.code_of(marker) {
            Some(id) => self.book.lit(id, tick).unwrap_or(true),
            None => true,
        }
    }

    /// [`ActiveMarkers::lit`] of the first `n` markers at `tick`.
    pub fn lit_mask(&self, n: usize, tick: u64) -> Vec<bool> {
        (0..n).map(|m| self.lit(m, tick)).collect()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::{MarkerStatus, Scenario, Stage, StageConfig};

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("m{i}")).collect()
    }

    #[test]
    fn markers_get_codes_by_index_and_bad_lists_are_refused() {
        let cfg = ActiveMarkersConfig { enabled: true, ..Default::default() };
        let a = ActiveMarkers::new(&cfg, &names(41)).unwrap().unwrap();
        assert_eq!(a.names().len(), 41);
        for m in 0..41 {
            assert_eq!(a.code_of(m), Some(m as u32));
            assert_eq!(a.marker_of(m as u32), Some(m));
            for tick in 0..40u64 {
                assert_eq!(a.lit(m, tick), a.book().lit(m as u32, tick).unwrap());
            }
        }
        let some = ActiveMarkersConfig { markers: vec!["m5".into(), "m2".into()], ..cfg.clone() };
        let a = ActiveMarkers::new(&some, &names(41)).unwrap().unwrap();
        assert_eq!((a.code_of(5), a.code_of(2), a.code_of(0)), (Some(0), Some(1), None));
        assert!((0..100).all(|t| a.lit(0, t)), "passive markers always show");
        assert_eq!(a.names(), ["m5", "m2"]);
        let bad = ActiveMarkersConfig { markers: vec!["nope".into()], ..cfg.clone() };
        assert!(ActiveMarkers::new(&bad, &names(41)).unwrap_err().to_string().contains("nope"));
        let twice = ActiveMarkersConfig { markers: vec!["m1".into(), "m1".into()], ..cfg.clone() };
        assert!(ActiveMarkers::new(&twice, &names(41)).is_err());
        let short = ActiveMarkersConfig { code_length: 12, ..cfg.clone() };
        let e = ActiveMarkers::new(&short, &names(41)).unwrap_err().to_string();
        assert!(e.contains("17 ids") && e.contains("41 markers"), "{e}");
        assert!(ActiveMarkers::new(&ActiveMarkersConfig::default(), &names(3)).unwrap().is_none());
    }

    /// On the stage: a dark marker emits no blob in any camera and is in no camera's `seen_by`; a lit
    /// one is rendered exactly as without active markers (same blobs, same truth).
    #[test]
    fn dark_markers_emit_nothing() {
        let passive = Stage::new(StageConfig { scenario: Scenario::CrossingHands, ..StageConfig::default() }).unwrap();
        let mut cfg = StageConfig { scenario: Scenario::CrossingHands, ..StageConfig::default() };
        cfg.active_markers.enabled = true;
        let stage = Stage::new(cfg).unwrap();
        let active = stage.active_markers().unwrap();
        let mut dark_seen = 0;
        for tick in [0u64, 1, 2, 3, 50, 51, 333] {
            let truth = stage.truth(tick);
            let truth_passive = passive.truth(tick);
            assert_eq!(truth.markers, truth_passive.markers);
            for m in 0..truth.markers.len() {
                if active.lit(m, tick) {
                    continue;
                }
                dark_seen += 1;
                assert_eq!(truth.seen_by[m], 0, "dark marker {m} at {tick}");
                for cam in 0..8 {
                    let (frame, status) = stage.render_detailed(cam, tick);
                    assert_eq!(status[m], MarkerStatus::Dark);
                    assert!(!frame.truth.contains(&Some(m)));
                }
            }
            for cam in 0..8 {
                let f = stage.render(cam, tick);
                for (c, t) in f.centroids.iter().zip(&f.truth) {
                    if let Some(m) = t {
                        assert!(active.lit(*m, tick));
                        // The blob is where the passive stage puts it, unless it merged there.
                        let p = passive.render(cam, tick);
                        if let Some(k) = p.truth.iter().position(|x| x == t) {
                            assert!((p.centroids[k].x - c.x).abs() < 1e-9 && (p.centroids[k].y - c.y).abs() < 1e-9);
                        }
                    }
                }
            }
        }
        assert!(dark_seen > 0);
    }

    #[test]
    fn active_markers_need_genlocked_centroid_cameras() {
        let mut cfg = StageConfig::default();
        cfg.active_markers.enabled = true;
        cfg.free_running = true;
        assert!(cfg.validate().unwrap_err().to_string().contains("free-running"));
        cfg.free_running = false;
        cfg.camera_output = crate::image::CameraOutput::Images;
        assert!(cfg.validate().unwrap_err().to_string().contains("images"));
        let mut cfg = StageConfig::default();
        cfg.active_markers.code_length = 30;
        assert!(cfg.validate().unwrap_err().to_string().contains("code-length"));
        let c: StageConfig = toml::from_str("[active-markers]\nenabled = true\ncode-length = 16\n").unwrap();
        assert!(c.active_markers.enabled && c.active_markers.code_length == 16);
        assert!(toml::from_str::<StageConfig>("[active-markers]\nbogus = 1\n").is_err());
    }
}
