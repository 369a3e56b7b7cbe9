//! Active markers: LEDs that blink their own identity code, decoded from which frames each track was
//! seen in, so those markers are labelled without a marker set and a swapped track is caught.
//!
//! # The signal
//!
//! Each active marker's LED is driven in step with the camera exposures (as the active markers of
//! PhaseSpace and Qualisys are, by the stage's sync: a radio or IR strobe from the cameras): in frame
//! set `seq` the LED of code `c` is on when bit `seq mod L` of its `L`-bit word is set, and off (no blob
//! in any camera) otherwise. The code's phase is therefore known from the frame-set sequence number:
//! there is no preamble and no cyclic-shift search. What a decoder observes per track and frame is one
//! bit: *seen* (the track got a 3D point) or *unseen*. Unseen covers three causes it cannot tell apart:
//! the LED was off, the marker was occluded (reconstructed in too few cameras), or the frame set was
//! lost (a gap in the sequence). All three read as "not seen"; only "seen in an off frame" (a point
//! the track cannot have had from its own LED) is a contradiction.
//!
//! # The code book ([`CodeBook`])
//!
//! Words are the `L`-bit ([`CodeBookParams::length`], 8..=24) strings with:
//!
//! - a constant number of off frames `z` ([`CodeBookParams::off_frames`]; weight `w = L - z`). An
//!   m-out-of-n (constant-weight) code detects every *unidirectional* error pattern, any number of bits
//!   all flipped the same way (B. Bose, T. R. N. Rao, "Theory of unidirectional error
//!   correcting/detecting codes", IEEE Trans. Computers C-31(6), 1982): here occlusions only ever turn
//!   an on frame into an unseen one;
//! - no run of more than [`CodeBookParams::max_off_run`] off frames, cyclically (default 1: the tracker
//!   bridges a one-frame gap with a dormant track, [`super::Tracker`]);
//! - a cyclic run of at least [`CodeBookParams::min_on_run`] on frames (default 3, the tracker's
//!   `confirm-frames`: a marker that reappears as a new, tentative track is seen in that many
//!   consecutive frames once per cycle and gets confirmed);
//! - pairwise Hamming distance at least [`CodeBookParams::min_distance`] `d` (asked >= 3; two words of
//!   the same weight differ in an even number of places, so odd values round up: `d = 2t`, `t >= 2`).
//!   Two words then share at most `w - t` on frames.
//!
//! The book is the *lexicode* of these words (J. H. Conway, N. J. A. Sloane, "Lexicographic codes:
//! error-correcting codes from game theory", IEEE Trans. Inf. Theory 32(3), 1986): the admissible
//! words in increasing numeric order (bit `i` = phase `i`), each kept when it is at distance `>= d`
//! from every word kept before. The construction is deterministic, so the sim and the daemon build the
//! same book from the same parameters, and code id `k` is the `k`-th word. With the defaults
//! (`max-off-run` 1, `min-on-run` 3, `d` 4, `z = (L + 4) / 4`) the books hold: L = 12: 17 ids,
//! 16: 75, 18: 166, 20: 379, 24: 1922 (the same sizes as an independent Python enumeration,
//! `tests/python/active_lexicode.py`). Constant-weight codes of these lengths are tabulated in
//! A. E. Brouwer, J. B. Shearer, N. J. A. Sloane, W. D. Smith, "A new table of constant weight codes",
//! IEEE Trans. Inf. Theory 36(6), 1990; the run limits make ours smaller than those bounds.
//!
//! # Decoding a window ([`CodeBook::decode`])
//!
//! A window is the seen/unseen bits of `L` consecutive frames, placed by phase. It decodes to the word
//! `c` when every seen frame is an on frame of `c` and at most `m` ([`DecoderParams::max_misses`],
//! `m < t`) of `c`'s on frames are unseen. Guarantees (`S` = the seen frames, `|S| >= w - m`):
//!
//! 1. *Unique*: two words containing `S` would share `>= w - m > w - t` on frames.
//! 2. *Occlusion never gives a wrong id*: if the track followed one marker of word `c` throughout, any
//!    number of occlusions and lost frames (any erasure burst) gives `c` or nothing: a word `c' != c`
//!    containing `S` shares `|S| >= w - m > w - t` on frames with `c`.
//! 3. More generally a window with `f` contradictions against its true word `c` (points the track got
//!    from elsewhere in `c`'s off frames) can decode to another word only when `f >= t - m`: with the
//!    defaults (`t = 2`, `m = 1`) one stray point and two occlusions in one window can.
//!
//! # The decoder ([`ActiveDecoder`])
//!
//! Per tracker track id it keeps the seen bits of the last 64 frames (a frame-set sequence gap counts
//! as unseen frames for every track: erasures). An id is **accepted** only when
//! [`DecoderParams::confirm_cycles`] consecutive, disjoint windows (default 2: the last `2 L` frames)
//! all decode to it: a track swapped once in those frames has one window wholly on one marker, which by
//! guarantee 2 decodes to that marker or to nothing, so two windows cannot agree on a third id; and they
//! cannot agree across the swap either. Once accepted, every frame is checked: a point in one of the
//! code's off frames is a **contradiction**: the id is dropped (the track swapped or took another
//! marker's point) and the track's history restarts at that frame, so it decodes its new marker afresh
//! within `confirm_cycles` cycles. After a swap, the new marker is on where the old word is off in at
//! least `t` frames per cycle, so a swap is caught within a cycle unless those frames are occluded.
//!
//! An accepted id is **withheld** (the track keeps it, but [`ActiveDecoder::label`] gives none) while
//! it is *suspect*: after the tracker reports the track in an ambiguous pair (two markers passing
//! close), or after it was unseen for [`DecoderParams::reverify_gap_frames`] or more consecutive frames
//! (longer than an off run: an occlusion, after which a dormant track may have taken another marker).
//! A suspect id is given again once a whole window after the suspect frame decodes to it, and dropped
//! when that has not happened within `confirm_cycles + 1` cycles.
//!
//! **One id, one track**: when a second track decodes an id another track holds, the one with more
//! seen frames in the last `confirm_cycles` cycles keeps it (on a tie the holder does: the later one
//! loses). Two live tracks can only both decode one code when they follow the same LED (a duplicate
//! reconstruction, or a marker that reappeared as a new track while its old one is still dormant).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Default code length, frames: 166 ids (two 41-marker performers and props), a 150 ms cycle at
/// 120 Hz.
pub const DEFAULT_CODE_LENGTH: u32 = 18;

/// Shortest code, frames.
pub const MIN_CODE_LENGTH: u32 = 8;
/// Longest code, frames (the lexicode search over 24-bit words takes ~0.1 s in a release build).
pub const MAX_CODE_LENGTH: u32 = 24;

/// History kept per track, frames.
const HISTORY_FRAMES: u32 = 64;

/// Errors of active-marker parameters.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ActiveError {
    /// A parameter is out of range.
    #[error("active markers: `{key}` = {value}: {allowed}")]
    Param {
        /// The key, kebab-case.
        key: &'static str,
        /// The value given.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// The parameters admit no word at all.
    #[error("active markers: no {length}-frame word has {off} off frames, runs of at most {max_off_run} off and one of {min_on_run} on frames")]
    NoWords {
        /// Code length.
        length: u32,
        /// Off frames per word.
        off: u32,
        /// Longest off run.
        max_off_run: u32,
        /// Shortest longest on run.
        min_on_run: u32,
    },
}

/// How the code book is built (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct CodeBookParams {
    /// Code length `L`, frames (8..=24).
    pub length: u32,
    /// Off frames per word; 0 = `(L + 4) / 4` (the count that gives the largest default book for most
    /// lengths: 16 -> 5, 18 -> 5, 20 -> 6, 24 -> 7).
    pub off_frames: u32,
    /// Longest run of consecutive off frames, cyclically (1.. ; 1 = never two off frames in a row).
    pub max_off_run: u32,
    /// Every word has a cyclic run of at least this many on frames (1..=L).
    pub min_on_run: u32,
    /// Minimum Hamming distance between two words (3..=8; odd values act as the next even one).
    pub min_distance: u32,
}

impl Default for CodeBookParams {
    fn default() -> Self {
        Self { length: DEFAULT_CODE_LENGTH, off_frames: 0, max_off_run: 1, min_on_run: 3, min_distance: 4 }
    }
}

impl CodeBookParams {
    /// The defaults with code length `length`.
    pub fn with_length(length: u32) -> Self {
        Self { length, ..Self::default() }
    }

    /// Off frames per word, the automatic choice resolved.
    pub fn resolved_off_frames(&self) -> u32 {
        if self.off_frames == 0 {
            (self.length + 4) / 4
        } else {
            self.off_frames
        }
    }

    fn check(&self) -> Result<(), ActiveError> {
        let err = |key, value: u32, allowed: String| Err(ActiveError::Param { key, value: value.to_string(), allowed });
        if !(MIN_CODE_LENGTH..=MAX_CODE_LENGTH).contains(&self.length) {
            return err("code-length", self.length, format!("allowed {MIN_CODE_LENGTH}..={MAX_CODE_LENGTH} frames"));
        }
        let z = self.resolved_off_frames();
        if z == 0 || z >= self.length {
            return err("off-frames", z, format!("allowed 1..{} (0 = automatic)", self.length));
        }
        if self.max_off_run == 0 {
            return err("max-off-run", 0, "allowed 1 or more".into());
        }
        if !(1..=self.length).contains(&self.min_on_run) {
            return err("min-on-run", self.min_on_run, format!("allowed 1..={}", self.length));
        }
        if !(3..=8).contains(&self.min_distance) {
            return err("min-distance", self.min_distance, "allowed 3..=8".into());
        }
        Ok(())
    }
}

/// Longest cyclic run of set bits of the `len`-bit word `v`.
fn longest_cyclic_run(v: u32, len: u32) -> u32 {
    let mask = word_mask(len);
    let v = v & mask;
    if v == mask {
        return len;
    }
    let mut y = u64::from(v) | (u64::from(v) << len);
    let mut n = 0;
    while y != 0 {
        y &= y << 1;
        n += 1;
    }
    n.min(len)
}

fn word_mask(len: u32) -> u32 {
    if len >= 32 {
        u32::MAX
    } else {
        (1u32 << len) - 1
    }
}

/// The deterministic code book of active-marker words (see the module documentation).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CodeBook {
    params: CodeBookParams,
    off: u32,
    distance: u32,
    /// The words in increasing order: id `k` is `words[k]`.
    words: Vec<u32>,
}

impl CodeBook {
    /// Build the lexicode for `params`. Fails on parameters out of range or that admit no word.
    pub fn new(params: CodeBookParams) -> Result<Self, ActiveError> {
        params.check()?;
        let len = params.length;
        let off = params.resolved_off_frames();
        let weight = len - off;
        let distance = params.min_distance + params.min_distance % 2;
        let mask = word_mask(len);
        let mut words: Vec<u32> = Vec::new();
        let mut admissible = 0usize;
        // Every `len`-bit word of weight `weight` in increasing order (Gosper's hack: the next larger
        // integer with the same number of set bits; HAKMEM item 175).
        let mut x: u64 = (1u64 << weight) - 1;
        let limit = 1u64 << len;
        while x < limit {
            let v = x as u32;
            if longest_cyclic_run(!v & mask, len) <= params.max_off_run
                && longest_cyclic_run(v, len) >= params.min_on_run
            {
                admissible += 1;
                if words.iter().all(|&y| (v ^ y).count_ones() >= distance) {
                    words.push(v);
                }
            }
            let c = x & x.wrapping_neg();
            let r = x + c;
            x = (((r ^ x) >> 2) / c) | r;
        }
        if admissible == 0 {
            return Err(ActiveError::NoWords {
                length: len,
                off,
                max_off_run: params.max_off_run,
                min_on_run: params.min_on_run,
            });
        }
        Ok(Self { params, off, distance, words })
    }

    /// The parameters it was built from.
    pub fn params(&self) -> &CodeBookParams {
        &self.params
    }

    /// Code length `L`, frames.
    pub fn length(&self) -> u32 {
        self.params.length
    }

    /// On frames per word `w`.
    pub fn weight(&self) -> u32 {
        self.params.length - self.off
    }

    /// The distance the book was built to (the even `d = 2t`).
    pub fn min_distance(&self) -> u32 {
        self.distance
    }

    /// Number of ids.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Whether the book has no word.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The words, id order (bit `i` = phase `i`).
    pub fn words(&self) -> &[u32] {
        &self.words
    }

    /// Word of id `id`.
    pub fn word(&self, id: u32) -> Option<u32> {
        self.words.get(id as usize).copied()
    }

    /// Whether code `id`'s LED is on in frame set `seq` (`None`: no such id).
    pub fn lit(&self, id: u32, seq: u64) -> Option<bool> {
        let phase = (seq % u64::from(self.params.length)) as u32;
        self.word(id).map(|w| (w >> phase) & 1 == 1)
    }

    /// The id of `word`, if it is one.
    pub fn id_of(&self, word: u32) -> Option<u32> {
        self.words.binary_search(&word).ok().map(|k| k as u32)
    }

    /// Decode one window of seen bits placed by phase (bit `i` = the window's frame of phase `i` was
    /// seen), allowing up to `max_misses` unseen on frames: the one word that contains every seen frame
    /// and misses at most `max_misses` of its on frames. See the module documentation for why the
    /// answer is unique and when it can be wrong; `max_misses` at or above `min_distance / 2` loses
    /// those guarantees (and then an ambiguous window gives `None`).
    pub fn decode(&self, seen: u32, max_misses: u32) -> Option<u32> {
        let len = self.params.length;
        let seen = seen & word_mask(len);
        let ones = seen.count_ones();
        let weight = self.weight();
        if ones > weight || ones + max_misses < weight {
            return None;
        }
        let missing = weight - ones;
        if missing == 0 {
            return self.id_of(seen);
        }
        // The unseen positions; choose `missing` of them (Gosper over their index mask).
        let mut zeros = [0u32; MAX_CODE_LENGTH as usize];
        let mut k = 0usize;
        for i in 0..len {
            if (seen >> i) & 1 == 0 {
                if let Some(slot) = zeros.get_mut(k) {
                    *slot = i;
                    k += 1;
                }
            }
        }
        let mut found = None;
        let mut sel: u64 = (1u64 << missing) - 1;
        let limit = 1u64 << k;
        while sel < limit {
            let mut candidate = seen;
            for (j, z) in zeros.iter().take(k).enumerate() {
                if (sel >> j) & 1 == 1 {
                    candidate |= 1 << z;
                }
            }
            if let Some(id) = self.id_of(candidate) {
                if found.is_some() {
                    return None;
                }
                found = Some(id);
            }
            let c = sel & sel.wrapping_neg();
            let r = sel + c;
            sel = (((r ^ sel) >> 2) / c) | r;
        }
        found
    }

    /// The window of `len` frames ending `offset` frames before frame `seq`, from a history whose bit
    /// `j` is frame `seq - j`, placed by phase.
    fn window(&self, history: u64, seq: u64, offset: u32) -> u32 {
        let len = self.params.length;
        let l = u64::from(len);
        let end = seq.wrapping_sub(u64::from(offset)) % l;
        let mut w = 0u32;
        for j in 0..len {
            if (history >> (offset + j)) & 1 == 1 {
                let phase = (end + l - u64::from(j) % l) % l;
                w |= 1 << phase;
            }
        }
        w
    }
}

/// Tuning of [`ActiveDecoder`] (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct DecoderParams {
    /// Unseen on frames a window may have and still decode (below `min-distance / 2`).
    pub max_misses: u32,
    /// Consecutive windows that must decode to the same id before it is accepted (1..; at most
    /// 64 / L).
    pub confirm_cycles: u32,
    /// A labelled track unseen for this many consecutive frames or more is re-verified when it is
    /// seen again (0 = never; default 2, one more than the longest off run).
    pub reverify_gap_frames: u32,
}

impl Default for DecoderParams {
    fn default() -> Self {
        Self { max_misses: 1, confirm_cycles: 2, reverify_gap_frames: 2 }
    }
}

/// Counters of an [`ActiveDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecoderStats {
    /// Frames given.
    pub frames: u64,
    /// Frame sets missing from the sequence (gaps), summed.
    pub frames_missing: u64,
    /// Times the sequence went backwards (every history cleared).
    pub resets: u64,
    /// Ids accepted by a track.
    pub decoded: u64,
    /// Ids dropped on a contradiction (a point in an off frame).
    pub contradictions: u64,
    /// Times a labelled track became suspect (ambiguous pair, or a gap).
    pub suspects: u64,
    /// Suspect ids verified again.
    pub reverified: u64,
    /// Suspect ids dropped unverified.
    pub unverified_dropped: u64,
    /// A second track decoded an id already held: one of the two lost it.
    pub contests: u64,
}

/// What the decoder knows of one track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackCode {
    /// The accepted code id, if any (given by [`ActiveDecoder::label`] unless `suspect`).
    pub id: Option<u32>,
    /// The id is being verified again (see the module documentation).
    pub suspect: bool,
    /// Seen frames over the code's on frames in the last `confirm_cycles` cycles, 0..=1 (0 without
    /// an id).
    pub confidence: f64,
}

#[derive(Debug, Clone, Copy)]
struct TrackBits {
    /// Bit `j`: seen in frame `last_seq - j`.
    seen: u64,
    /// Frames of history (capped at 64).
    frames: u32,
    /// Consecutive unseen frames up to now.
    unseen_run: u64,
    id: Option<u32>,
    suspect_since: Option<u64>,
}

impl TrackBits {
    fn new() -> Self {
        Self { seen: 0, frames: 0, unseen_run: 0, id: None, suspect_since: None }
    }
}

/// Decodes active-marker ids per tracker track (see the module documentation).
#[derive(Debug, Clone)]
pub struct ActiveDecoder {
    book: CodeBook,
    params: DecoderParams,
    tracks: BTreeMap<u32, TrackBits>,
    /// Per code id, the track holding it.
    owner: Vec<Option<u32>>,
    last_seq: Option<u64>,
    stats: DecoderStats,
}

impl ActiveDecoder {
    /// A decoder for `book`; fails when `params` are out of range for it.
    pub fn new(book: CodeBook, params: DecoderParams) -> Result<Self, ActiveError> {
        let t = book.min_distance() / 2;
        if params.max_misses >= t {
            return Err(ActiveError::Param {
                key: "max-misses",
                value: params.max_misses.to_string(),
                allowed: format!("allowed 0..{t} (below min-distance / 2)"),
            });
        }
        if params.confirm_cycles == 0 || params.confirm_cycles * book.length() > HISTORY_FRAMES {
            return Err(ActiveError::Param {
                key: "confirm-cycles",
                value: params.confirm_cycles.to_string(),
                allowed: format!("allowed 1..={} for {}-frame codes", HISTORY_FRAMES / book.length(), book.length()),
            });
        }
        let owner = vec![None; book.len()];
        Ok(Self { book, params, tracks: BTreeMap::new(), owner, last_seq: None, stats: DecoderStats::default() })
    }

    /// The code book.
    pub fn book(&self) -> &CodeBook {
        &self.book
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// The code id to label track `track` with in the last frame: accepted and not suspect.
    pub fn label(&self, track: u32) -> Option<u32> {
        self.tracks.get(&track).filter(|t| t.suspect_since.is_none()).and_then(|t| t.id)
    }

    /// The track holding code `id`, if any.
    pub fn track_of(&self, id: u32) -> Option<u32> {
        self.owner.get(id as usize).copied().flatten()
    }

    /// What the decoder knows of `track` (`None`: not a live track).
    pub fn track(&self, track: u32) -> Option<TrackCode> {
        let t = self.tracks.get(&track)?;
        let span = self.params.confirm_cycles * self.book.length();
        let confidence = match t.id {
            None => 0.0,
            Some(_) => {
                let seen = (t.seen & low_bits(span.min(t.frames))).count_ones();
                (f64::from(seen) / f64::from(self.params.confirm_cycles * self.book.weight())).min(1.0)
            }
        };
        Some(TrackCode { id: t.id, suspect: t.suspect_since.is_some(), confidence })
    }

    /// Feed frame set `seq`: `live` = every track the tracker holds (dormant ones included; tracks not
    /// listed are forgotten and free their ids), `seen` = the tracks that got a point in this frame,
    /// `ambiguous` = tracks in an ambiguous pair this frame. Frame sets missing between the last `seq`
    /// and this one are unseen frames for every track; a `seq` at or before the last one clears every
    /// history (the sequence restarted).
    pub fn update(&mut self, seq: u64, live: &[u32], seen: &[u32], ambiguous: &[u32]) {
        self.stats.frames += 1;
        let gap = match self.last_seq {
            Some(last) if seq > last => seq - last,
            Some(_) => {
                self.stats.resets += 1;
                self.tracks.clear();
                self.owner.iter_mut().for_each(|o| *o = None);
                1
            }
            None => 1,
        };
        self.stats.frames_missing += gap - 1;
        self.last_seq = Some(seq);

        let mut seen_sorted: Vec<u32> = seen.to_vec();
        seen_sorted.sort_unstable();
        let mut live_sorted: Vec<u32> = live.iter().chain(seen).copied().collect();
        live_sorted.sort_unstable();
        live_sorted.dedup();
        // Forget tracks the tracker retired.
        let owner = &mut self.owner;
        self.tracks.retain(|id, t| {
            let keep = live_sorted.binary_search(id).is_ok();
            if !keep {
                if let Some(slot) = t.id.and_then(|c| owner.get_mut(c as usize)) {
                    *slot = None;
                }
            }
            keep
        });

        let len = self.book.length();
        let l = u64::from(len);
        for &tid in &live_sorted {
            let is_seen = seen_sorted.binary_search(&tid).is_ok();
            let t = self.tracks.entry(tid).or_insert_with(TrackBits::new);
            let fresh = t.frames == 0;
            if !fresh {
                t.seen = if gap >= u64::from(HISTORY_FRAMES) { 0 } else { t.seen << gap };
            }
            t.frames = if fresh { 1 } else { (u64::from(t.frames) + gap).min(u64::from(HISTORY_FRAMES)) as u32 };
            let gap_before = if fresh { 0 } else { t.unseen_run + (gap - 1) };
            if is_seen {
                t.seen |= 1;
                t.unseen_run = 0;
            } else {
                t.unseen_run = gap_before + 1;
            }
            let Some(code) = t.id else { continue };
            // A point in an off frame: the track is not on this LED any more.
            if is_seen && self.book.lit(code, seq) == Some(false) {
                t.id = None;
                t.suspect_since = None;
                t.seen = 1;
                t.frames = 1;
                if let Some(slot) = self.owner.get_mut(code as usize) {
                    *slot = None;
                }
                self.stats.contradictions += 1;
                continue;
            }
            let reverify = self.params.reverify_gap_frames > 0
                && is_seen
                && gap_before >= u64::from(self.params.reverify_gap_frames);
            if reverify || ambiguous.contains(&tid) {
                if t.suspect_since.is_none() {
                    self.stats.suspects += 1;
                }
                t.suspect_since = Some(seq);
            }
            if let Some(since) = t.suspect_since {
                let after = seq.saturating_sub(since) + 1;
                if after >= l
                    && self.book.decode(self.book.window(t.seen, seq, 0), self.params.max_misses) == Some(code)
                {
                    t.suspect_since = None;
                    self.stats.reverified += 1;
                } else if after >= l * u64::from(self.params.confirm_cycles + 1) {
                    t.id = None;
                    t.suspect_since = None;
                    if let Some(slot) = self.owner.get_mut(code as usize) {
                        *slot = None;
                    }
                    self.stats.unverified_dropped += 1;
                }
            }
        }

        // Tracks without an id: decode.
        let cycles = self.params.confirm_cycles;
        let span = cycles * len;
        let need = self.book.weight().saturating_sub(self.params.max_misses);
        let mut accepted: Vec<(u32, u32, u32)> = Vec::new(); // (track, id, strength)
        for &tid in &live_sorted {
            let Some(t) = self.tracks.get(&tid) else { continue };
            if t.id.is_some() || t.frames < span {
                continue;
            }
            let mut agreed = None;
            for k in 0..cycles {
                let w = self.book.window(t.seen, seq, k * len);
                if w.count_ones() < need {
                    agreed = None;
                    break;
                }
                match (self.book.decode(w, self.params.max_misses), agreed) {
                    (Some(c), None) if k == 0 => agreed = Some(c),
                    (Some(c), Some(a)) if c == a => {}
                    _ => {
                        agreed = None;
                        break;
                    }
                }
            }
            if let Some(c) = agreed {
                accepted.push((tid, c, (t.seen & low_bits(span)).count_ones()));
            }
        }
        for (tid, code, strength) in accepted {
            let holder = self.owner.get(code as usize).copied().flatten();
            let win = match holder {
                None => true,
                Some(h) if h == tid => true,
                Some(h) => {
                    self.stats.contests += 1;
                    let holder_strength =
                        self.tracks.get(&h).map_or(0, |o| (o.seen & low_bits(span.min(o.frames))).count_ones());
                    if strength > holder_strength {
                        if let Some(o) = self.tracks.get_mut(&h) {
                            o.id = None;
                            o.suspect_since = None;
                        }
                        true
                    } else {
                        false
                    }
                }
            };
            if win {
                if let (Some(slot), Some(t)) = (self.owner.get_mut(code as usize), self.tracks.get_mut(&tid)) {
                    *slot = Some(tid);
                    t.id = Some(code);
                    t.suspect_since = None;
                    self.stats.decoded += 1;
                }
            }
        }
    }
}

fn low_bits(n: u32) -> u64 {
    if n >= 64 {
        u64::MAX
    } else {
        (1u64 << n) - 1
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    fn book(len: u32) -> CodeBook {
        CodeBook::new(CodeBookParams::with_length(len)).unwrap()
    }

    /// Every length 8..=24 with the defaults: every word has the weight, no off run longer than one
    /// frame, an on run of 3+, and every pair (all of them) is at distance >= 4. The sizes are those
    /// of an independent Python enumeration (tests/python/active_lexicode.py) of the same lexicode.
    #[test]
    fn code_books_have_their_properties_exhaustively() {
        let sizes = [(12, 17), (16, 75), (18, 166), (20, 379), (24, 1922)];
        for len in MIN_CODE_LENGTH..=MAX_CODE_LENGTH {
            let b = book(len);
            let w = b.weight();
            assert_eq!(w, len - (len + 4) / 4);
            assert!(!b.is_empty(), "L = {len}");
            let mut min_d = u32::MAX;
            for (i, &x) in b.words().iter().enumerate() {
                assert_eq!(x.count_ones(), w);
                assert_eq!(x >> len, 0);
                assert!(longest_cyclic_run(!x & word_mask(len), len) <= 1, "L = {len}, word {x:#b}");
                assert!(longest_cyclic_run(x, len) >= 3);
                for &y in &b.words()[i + 1..] {
                    min_d = min_d.min((x ^ y).count_ones());
                }
                assert_eq!(b.id_of(x), Some(i as u32));
            }
            if b.len() > 1 {
                assert!(min_d >= 4, "L = {len}: distance {min_d}");
            }
            if let Some(&(_, n)) = sizes.iter().find(|(l, _)| *l == len) {
                assert_eq!(b.len(), n, "L = {len}");
            }
        }
        assert_eq!(book(DEFAULT_CODE_LENGTH).len(), 166);
        // Distance 6 (odd 5 rounds up) is honoured too.
        let b6 = CodeBook::new(CodeBookParams { min_distance: 5, ..CodeBookParams::with_length(20) }).unwrap();
        assert_eq!(b6.min_distance(), 6);
        for (i, &x) in b6.words().iter().enumerate() {
            for &y in &b6.words()[i + 1..] {
                assert!((x ^ y).count_ones() >= 6);
            }
        }
        // Two off frames in a row allowed: longer off runs appear, never beyond 2.
        let b2 = CodeBook::new(CodeBookParams { max_off_run: 2, ..CodeBookParams::with_length(16) }).unwrap();
        assert!(b2.words().iter().any(|&x| longest_cyclic_run(!x & 0xffff, 16) == 2));
        assert!(b2.words().iter().all(|&x| longest_cyclic_run(!x & 0xffff, 16) <= 2));
        assert!(b2.len() > book(16).len());
    }

    /// The lexicode is deterministic: the same parameters, the same words (the first three of the
    /// default book as the independent Python enumeration lists them: the smallest 18-bit weight-13
    /// words with isolated zeros at distance >= 4 from the ones before).
    #[test]
    fn the_default_book_is_fixed() {
        let b = book(18);
        assert_eq!(b, book(18));
        assert_eq!(&b.words()[..3], &[0x155FF, 0x15AFF, 0x15F5F]);
        assert!(b.words().windows(2).all(|p| p[0] < p[1]));
    }

    /// Exhaustive decode guarantees on the default book: every word with any one on frame unseen
    /// decodes to itself; every subset of a word's on frames (every erasure pattern, 2^13 per word)
    /// decodes to that word or to nothing, never to another word; a window with one stray point
    /// (a seen off frame) never decodes to the true word.
    #[test]
    fn decode_never_gives_another_word_under_erasures() {
        let b = book(18);
        let w = b.weight();
        for (id, &c) in b.words().iter().enumerate() {
            let id = id as u32;
            assert_eq!(b.decode(c, 1), Some(id));
            assert_eq!(b.decode(c, 0), Some(id));
            let ones: Vec<u32> = (0..18).filter(|i| (c >> i) & 1 == 1).collect();
            for &i in &ones {
                assert_eq!(b.decode(c & !(1 << i), 1), Some(id));
                assert_eq!(b.decode(c & !(1 << i), 0), None);
            }
            for sub in 0u32..(1 << w) {
                let mut s = 0u32;
                for (j, &i) in ones.iter().enumerate() {
                    if (sub >> j) & 1 == 1 {
                        s |= 1 << i;
                    }
                }
                let d = b.decode(s, 1);
                assert!(d.is_none() || d == Some(id), "word {id}, seen {s:#b} decoded {d:?}");
            }
            for i in (0..18).filter(|i| (c >> i) & 1 == 0) {
                assert_ne!(b.decode(c | (1 << i), 1), Some(id));
            }
        }
    }

    #[test]
    fn bad_parameters_are_refused() {
        let e = CodeBook::new(CodeBookParams::with_length(40)).unwrap_err().to_string();
        assert!(e.contains("code-length") && e.contains("8..=24"), "{e}");
        assert!(CodeBook::new(CodeBookParams { min_distance: 2, ..Default::default() }).is_err());
        assert!(CodeBook::new(CodeBookParams { off_frames: 18, ..Default::default() }).is_err());
        let none = CodeBook::new(CodeBookParams { off_frames: 12, ..CodeBookParams::with_length(16) });
        assert!(matches!(none, Err(ActiveError::NoWords { .. })), "{none:?}");
        let b = book(18);
        assert!(ActiveDecoder::new(b.clone(), DecoderParams { max_misses: 2, ..Default::default() }).is_err());
        assert!(ActiveDecoder::new(b.clone(), DecoderParams { confirm_cycles: 4, ..Default::default() }).is_err());
        assert!(ActiveDecoder::new(b, DecoderParams { confirm_cycles: 0, ..Default::default() }).is_err());
    }

    /// Simulated tracks: `tracks[k]` = (track id, code id it follows from frame `from`); a frame is seen
    /// when the code is lit and a random draw passes `visible` (occlusion).
    struct Sim {
        dec: ActiveDecoder,
        rng: Pcg64,
    }

    impl Sim {
        fn new(seed: u64) -> Self {
            Self {
                dec: ActiveDecoder::new(book(18), DecoderParams::default()).unwrap(),
                rng: Pcg64::seed_from_u64(seed),
            }
        }

        /// One frame: each (track, code) seen when lit and not occluded (probability `occluded`).
        fn frame(&mut self, seq: u64, tracks: &[(u32, u32)], occluded: f64, ambiguous: &[u32]) {
            let live: Vec<u32> = tracks.iter().map(|t| t.0).collect();
            let mut seen = Vec::new();
            for &(t, c) in tracks {
                if self.dec.book().lit(c, seq) == Some(true) && !self.rng.gen_bool(occluded) {
                    seen.push(t);
                }
            }
            self.dec.update(seq, &live, &seen, ambiguous);
        }
    }

    /// 40 tracks on 40 codes with 3 % random occlusion: each is labelled with its own code, first at
    /// frame 2L - 1 at the earliest, every label ever given is right, and all are labelled by 6 cycles.
    #[test]
    fn tracks_decode_their_codes_under_occlusion() {
        let mut sim = Sim::new(5);
        let tracks: Vec<(u32, u32)> = (0..40).map(|k| (100 + k, (k * 4) % 166)).collect();
        let mut first = vec![None; 40];
        for seq in 0..300u64 {
            sim.frame(seq, &tracks, 0.03, &[]);
            for (k, &(t, c)) in tracks.iter().enumerate() {
                if let Some(l) = sim.dec.label(t) {
                    assert_eq!(l, c, "track {t} at {seq}");
                    first[k].get_or_insert(seq);
                }
            }
        }
        for f in &first {
            let f = f.expect("decoded");
            assert!((35..=6 * 18).contains(&f), "first decode at {f}");
        }
        assert_eq!(sim.dec.stats().contradictions, 0);
        let tc = sim.dec.track(100).unwrap();
        assert!(tc.confidence > 0.8 && tc.confidence <= 1.0, "{tc:?}");
    }

    /// Dropped frame sets (every 20th sequence number missing) are erasures: the codes still decode,
    /// never wrongly; the missing sets are counted.
    #[test]
    fn sequence_gaps_are_erasures() {
        let mut sim = Sim::new(6);
        let tracks: Vec<(u32, u32)> = (0..10).map(|k| (k, k * 13)).collect();
        let mut labelled_at = None;
        for seq in (0..400u64).filter(|s| s % 20 != 3) {
            sim.frame(seq, &tracks, 0.0, &[]);
            let all = tracks.iter().all(|&(t, c)| {
                let l = sim.dec.label(t);
                assert!(l.is_none() || l == Some(c));
                l == Some(c)
            });
            if all {
                labelled_at.get_or_insert(seq);
            }
        }
        // At most one missing set per window: decoded at the first chance (2L frames in).
        assert_eq!(labelled_at, Some(35));
        assert_eq!(sim.dec.stats().frames_missing, 20);
        // The sequence going back clears everything.
        sim.frame(5, &tracks, 0.0, &[]);
        assert_eq!(sim.dec.stats().resets, 1);
        assert!(tracks.iter().all(|&(t, _)| sim.dec.label(t).is_none()));
    }

    /// An injected swap: tracks 1 and 2 follow codes 10 and 20, and at frame 200 exchange markers. Both
    /// contradictions are found within one cycle, both tracks are relabelled with their new codes
    /// within two cycles of the later one, and no label is wrong after it. With the swap frame
    /// reported ambiguous (as the tracker does when two markers pass close), no label is ever wrong.
    #[test]
    fn an_injected_swap_is_detected_and_recovers() {
        for flagged in [false, true] {
            let mut sim = Sim::new(7);
            let (a, b) = (10u32, 20u32);
            let mut detected = None;
            let mut recovered = None;
            let mut wrong = 0;
            for seq in 0..400u64 {
                let tracks = if seq < 200 { [(1, a), (2, b)] } else { [(1, b), (2, a)] };
                let amb: &[u32] = if flagged && seq == 200 { &[1, 2] } else { &[] };
                sim.frame(seq, &tracks, 0.0, amb);
                if seq == 199 {
                    assert_eq!((sim.dec.label(1), sim.dec.label(2)), (Some(a), Some(b)));
                }
                if detected.is_none() && sim.dec.stats().contradictions == 2 {
                    detected = Some(seq);
                }
                for &(t, c) in &tracks {
                    if sim.dec.label(t).is_some_and(|l| l != c) {
                        wrong += 1;
                        assert!(detected.is_none(), "wrong label after detection at {seq}");
                    }
                }
                if seq > 200 && recovered.is_none() && tracks.iter().all(|&(t, c)| sim.dec.label(t) == Some(c)) {
                    recovered = Some(seq);
                }
            }
            let d = detected.expect("swap detected");
            assert!((200..200 + 18).contains(&d), "detected at {d}");
            let r = recovered.expect("recovered");
            assert!(r <= d + 2 * 18, "recovered at {r}, detected {d}");
            if flagged {
                assert_eq!(wrong, 0, "labels withheld after the ambiguous frame");
            } else {
                assert!(wrong > 0, "the unflagged swap is labelled wrong until detected");
            }
            assert_eq!(sim.dec.stats().contradictions, 2);
        }
    }

    /// One id, one track: a second track on the same LED (a duplicate) does not take the id while the
    /// holder is seen; when the holder goes unseen (dormant, an old fragment), the newcomer with more
    /// evidence takes it; the holder forgotten by the tracker frees it.
    #[test]
    fn an_id_is_never_on_two_tracks() {
        let mut sim = Sim::new(8);
        for seq in 0..100u64 {
            sim.frame(seq, &[(1, 33)], 0.0, &[]);
        }
        assert_eq!(sim.dec.label(1), Some(33));
        for seq in 100..200u64 {
            sim.frame(seq, &[(1, 33), (2, 33)], 0.0, &[]);
            assert_eq!(sim.dec.label(2), None, "the later track loses the tie");
            assert_eq!(sim.dec.track_of(33), Some(1));
        }
        assert!(sim.dec.stats().contests > 0);
        // Track 1 dormant (live but unseen): track 2 takes over once stronger.
        let mut moved = None;
        for seq in 200..260u64 {
            let seen: Vec<u32> = if sim.dec.book().lit(33, seq) == Some(true) { vec![2] } else { vec![] };
            sim.dec.update(seq, &[1, 2], &seen, &[]);
            let holders = [1u32, 2].iter().filter(|t| sim.dec.label(**t) == Some(33)).count();
            assert!(holders <= 1);
            if sim.dec.label(2) == Some(33) {
                moved.get_or_insert(seq);
            }
        }
        assert!(moved.is_some());
        assert_eq!(sim.dec.track(1).unwrap().id, None);
        sim.dec.update(260, &[], &[], &[]);
        assert_eq!(sim.dec.track_of(33), None);
    }

    /// A passive marker (seen every frame) never decodes; a track reappearing after an occlusion is
    /// re-verified (withheld for a window) before its label comes back.
    #[test]
    fn passive_markers_never_decode_and_gaps_reverify() {
        let mut dec = ActiveDecoder::new(book(18), DecoderParams::default()).unwrap();
        for seq in 0..500u64 {
            let lit = dec.book().lit(7, seq) == Some(true);
            let hidden = (300..305).contains(&seq);
            let seen: Vec<u32> = std::iter::once(1).chain((lit && !hidden).then_some(2)).collect();
            dec.update(seq, &[1, 2], &seen, &[]);
            assert_eq!(dec.label(1), None);
            if (306..322).contains(&seq) {
                assert_eq!(dec.label(2), None, "withheld at {seq}");
            }
            if seq == 499 {
                assert_eq!(dec.label(2), Some(7));
            }
        }
        let s = dec.stats();
        assert_eq!((s.suspects, s.reverified, s.contradictions), (1, 1, 0));
    }
}
