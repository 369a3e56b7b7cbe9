//! `[active-markers]`: labels from active markers' blinking codes, in the live pipeline.
//!
//! Each frame, after tracking, the tracks' seen/unseen bits go to the engine's
//! [`ActiveDecoder`] (see [`mocap_engine::track::active`] for the code book, the decoding rule and
//! its guarantees) together with every live track (dormant ones are "unseen") and the tracker's
//! ambiguous pairs (their ids are withheld until verified again). A track whose code id is decoded is
//! labelled with `names[id]` ([`crate::take::Frame3D::labels`]); an id without a name is
//! labelled `A<id>` (`A007`). These labels take precedence over the marker-set labeller of the live
//! skeleton for the markers they name ([`override_labels`]).
//!
//! On the simulated stage `names` defaults to the stage's active markers in code-id order
//! ([`mocap_sim::ActiveMarkers::names`]; every marker of the stage when `[sim.active-markers]` is
//! off), so the simulator's marker names come back as labels.

use mocap_engine::track::active::{
    ActiveDecoder, CodeBook, CodeBookParams, DecoderParams, DecoderStats, DEFAULT_CODE_LENGTH,
};
use mocap_engine::track::{AmbiguousPair, Tracker};
use serde::{Deserialize, Serialize};

use crate::config::{Config, StageKind};
use crate::take::{Frame3D, TrackLabel};

/// `[active-markers]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct ActiveMarkersConfig {
    /// Decode active-marker codes and label the tracks with them.
    pub enabled: bool,
    /// Code length, frames (8..=24): the LEDs' code book (as the markers are programmed; the
    /// simulator's `[sim.active-markers] code-length`).
    pub code_length: u32,
    /// Marker name of each code id, id order; empty = the simulated stage's active markers.
    pub names: Vec<String>,
}

impl Default for ActiveMarkersConfig {
    fn default() -> Self {
        Self { enabled: false, code_length: DEFAULT_CODE_LENGTH, names: Vec::new() }
    }
}

impl ActiveMarkersConfig {
    /// Range checks (without building the code book).
    pub fn check(&self) -> Result<(), String> {
        let (lo, hi) = (mocap_engine::track::active::MIN_CODE_LENGTH, mocap_engine::track::active::MAX_CODE_LENGTH);
        if !(lo..=hi).contains(&self.code_length) {
            return Err(format!("[active-markers] code-length = {}: allowed {lo}..={hi} frames", self.code_length));
        }
        for (i, n) in self.names.iter().enumerate() {
            if n.trim().is_empty() {
                return Err(format!("[active-markers] names: entry {} is empty", i + 1));
            }
            if self.names.get(..i).is_some_and(|before| before.contains(n)) {
                return Err(format!("[active-markers] names: {n:?} is given twice"));
            }
        }
        Ok(())
    }
}

/// The live decoder of one run, with the names of its ids.
#[derive(Debug, Clone)]
pub struct ActiveLabeller {
    decoder: ActiveDecoder,
    names: Vec<String>,
    live: Vec<u32>,
    seen: Vec<u32>,
    ambiguous: Vec<u32>,
}

impl ActiveLabeller {
    /// The labeller for `cfg` (`None` when `[active-markers]` is off). Fails when the code book
    /// cannot be built or has fewer ids than names.
    pub fn from_config(cfg: &Config) -> Result<Option<Self>, String> {
        let a = &cfg.active_markers;
        if !a.enabled {
            return Ok(None);
        }
        let names = if a.names.is_empty() && cfg.stage.kind == StageKind::Sim {
            let stage = mocap_sim::Stage::new(cfg.sim.clone()).map_err(|e| format!("[sim] {e}"))?;
            match stage.active_markers() {
                Some(active) => active.names().to_vec(),
                None => stage.marker_names(),
            }
        } else {
            a.names.clone()
        };
        Self::new(a.code_length, names).map(Some)
    }

    /// A labeller for codes of `code_length` frames, id `k` named `names[k]`.
    pub fn new(code_length: u32, names: Vec<String>) -> Result<Self, String> {
        let book =
            CodeBook::new(CodeBookParams::with_length(code_length)).map_err(|e| format!("[active-markers] {e}"))?;
        if names.len() > book.len() {
            return Err(format!(
                "[active-markers] {} names, but a {code_length}-frame code has {} ids: use a longer code-length",
                names.len(),
                book.len()
            ));
        }
        let decoder =
            ActiveDecoder::new(book, DecoderParams::default()).map_err(|e| format!("[active-markers] {e}"))?;
        Ok(Self { decoder, names, live: Vec::new(), seen: Vec::new(), ambiguous: Vec::new() })
    }

    /// The decoder's counters.
    pub fn stats(&self) -> DecoderStats {
        self.decoder.stats()
    }

    /// The decoder.
    pub fn decoder(&self) -> &ActiveDecoder {
        &self.decoder
    }

    /// The name of code `id`.
    pub fn name(&self, id: u32) -> String {
        self.names.get(id as usize).cloned().unwrap_or_else(|| format!("A{id:03}"))
    }

    /// Feed frame set `seq`: `ids` = this frame's track id per point ([`Tracker::INVALID_ID`] for an
    /// ignored point), `live` = every track the tracker holds, `ambiguous` = its ambiguous pairs.
    /// Returns the labelled tracks of this frame, in point order.
    pub fn update(
        &mut self,
        seq: u64,
        ids: &[u32],
        live: impl Iterator<Item = u32>,
        ambiguous: &[AmbiguousPair],
    ) -> Vec<TrackLabel> {
        self.live.clear();
        self.live.extend(live);
        self.seen.clear();
        self.seen.extend(ids.iter().copied().filter(|&i| i != Tracker::INVALID_ID));
        self.ambiguous.clear();
        self.ambiguous.extend(ambiguous.iter().flat_map(|p| [p.a, p.b]));
        self.decoder.update(seq, &self.live, &self.seen, &self.ambiguous);
        ids.iter()
            .filter_map(|&track| self.decoder.label(track).map(|id| TrackLabel { track, id, name: self.name(id) }))
            .collect()
    }
}

/// Give the active markers' labels precedence over a marker-set labeller's: `labels[i]` is point
/// `i`'s marker index in a set whose marker names are `set_names`. A point with an active label gets
/// that marker's index (`None` when the set has no such marker) and no other point keeps it.
pub fn override_labels(labels: &mut [Option<usize>], frame: &Frame3D, set_names: &[&str]) {
    if frame.labels.is_empty() {
        return;
    }
    for (i, p) in frame.points.iter().enumerate() {
        let Some(name) = frame.labels.iter().find(|l| l.track == p.track).map(|l| l.name.as_str()) else { continue };
        let m = set_names.iter().position(|n| *n == name);
        if let Some(m) = m {
            for (j, l) in labels.iter_mut().enumerate() {
                if j != i && *l == Some(m) {
                    *l = None;
                }
            }
        }
        if let Some(slot) = labels.get_mut(i) {
            *slot = m;
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::take::TrackedPoint;
    use mocap_drivers::HostTime;

    #[test]
    fn config_is_checked_and_names_default_from_the_sim() {
        let cfg = ActiveMarkersConfig::default();
        cfg.check().unwrap();
        assert!(ActiveMarkersConfig { code_length: 7, ..cfg.clone() }.check().unwrap_err().contains("8..=24"));
        let twice = ActiveMarkersConfig { names: vec!["a".into(), "a".into()], ..cfg.clone() };
        assert!(twice.check().unwrap_err().contains("twice"));
        let text =
            "[stage]\nkind = \"sim\"\n[sim]\nscenario = \"crossing-hands\"\n[sim.active-markers]\nenabled = true\n\
                    markers = [\"LWRA\", \"RWRA\"]\n[active-markers]\nenabled = true\n";
        let config = Config::parse(text, "test").unwrap();
        let l = ActiveLabeller::from_config(&config).unwrap().unwrap();
        assert_eq!((l.name(0), l.name(1), l.name(7)), ("LWRA".into(), "RWRA".into(), "A007".into()));
        let off = Config::parse("[stage]\nkind = \"sim\"\n", "test").unwrap();
        assert!(ActiveLabeller::from_config(&off).unwrap().is_none());
        let e = ActiveLabeller::new(12, (0..20).map(|i| format!("m{i}")).collect()).unwrap_err();
        assert!(e.contains("17 ids"), "{e}");
    }

    /// Two tracks blinking codes 0 and 1 get their names after two cycles; a passive one never does.
    #[test]
    fn labels_come_from_the_codes() {
        let mut l = ActiveLabeller::new(18, vec!["LWRA".into(), "RWRA".into()]).unwrap();
        let book = l.decoder().book().clone();
        for seq in 0..40u64 {
            let mut ids = vec![9];
            for (track, code) in [(3u32, 0u32), (4, 1)] {
                if book.lit(code, seq) == Some(true) {
                    ids.push(track);
                }
            }
            ids.push(Tracker::INVALID_ID);
            let labels = l.update(seq, &ids, [3u32, 4, 9].into_iter(), &[]);
            let want: Vec<TrackLabel> = ids
                .iter()
                .filter(|_| seq >= 35)
                .filter_map(|&track| match track {
                    3 => Some(TrackLabel { track, id: 0, name: "LWRA".into() }),
                    4 => Some(TrackLabel { track, id: 1, name: "RWRA".into() }),
                    _ => None,
                })
                .collect();
            assert_eq!(labels, want, "at {seq}");
        }
        assert!(l.stats().decoded == 2);
    }

    #[test]
    fn active_labels_override_the_marker_set() {
        let point = |track: u32| TrackedPoint {
            track,
            position_m: [0.0; 3],
            residual_px: 0.0,
            residual_m: 0.0,
            camera_mask: 1,
            cameras: 2,
        };
        let frame = Frame3D {
            tick: 0,
            host_time: HostTime(0),
            points: vec![point(0), point(1), point(2), point(3)],
            cameras_missing: 0,
            out_of_sync: 0,
            rigid_bodies: Vec::new(),
            labels: vec![
                TrackLabel { track: 1, id: 0, name: "B".into() },
                TrackLabel { track: 2, id: 1, name: "Z".into() },
            ],
        };
        let mut labels = vec![Some(1), Some(0), Some(2), Some(3)];
        override_labels(&mut labels, &frame, &["A", "B", "C", "D"]);
        assert_eq!(labels, vec![None, Some(1), None, Some(3)]);
    }
}
