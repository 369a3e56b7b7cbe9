//! The learned static background (subtracted before thresholding) and the camera mask (pixels ignored),
//! learned from still captures without markers, like Vicon's auto-mask.

use super::{dims, DetectError, DetectParams, Frame, Sample};

/// How a [`Background`] summarises its frames per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackgroundMethod {
    /// The median: robust to a marker or person passing through a few frames.
    Median,
    /// The maximum: also removes flicker (a static light's brightest state), at the cost of any passing
    /// bright thing staying in the background.
    Max,
}

/// A per-pixel background level, subtracted (saturating at 0) from every frame before thresholding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Background {
    width: usize,
    height: usize,
    level: Vec<u16>,
}

impl Background {
    /// Learn from still frames of the empty volume (all of one size).
    pub fn learn<F: Frame>(frames: &[&F], method: BackgroundMethod) -> Result<Background, DetectError> {
        let (w, h) = same_size(frames, "background")?;
        let mut level = Vec::with_capacity(w * h);
        let mut column: Vec<u16> = Vec::with_capacity(frames.len());
        for i in 0..w * h {
            column.clear();
            column.extend(frames.iter().map(|f| to_u16(f.samples()[i])));
            let v = match method {
                BackgroundMethod::Max => column.iter().copied().max().unwrap_or(0),
                BackgroundMethod::Median => {
                    let mid = column.len() / 2;
                    *column.select_nth_unstable(mid).1
                }
            };
            level.push(v);
        }
        Ok(Background { width: w, height: h, level })
    }

    /// A background from explicit levels (`width * height`, row by row).
    pub fn from_levels(width: usize, height: usize, level: Vec<u16>) -> Result<Background, DetectError> {
        if width.checked_mul(height) != Some(level.len()) {
            return Err(DetectError::BadImage { width, height, len: level.len() });
        }
        Ok(Background { width, height, level })
    }

    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The level at a pixel, `None` outside.
    pub fn get(&self, x: usize, y: usize) -> Option<u16> {
        (x < self.width && y < self.height).then(|| self.level[y * self.width + x])
    }
}

/// Pixels to ignore (treated as black), e.g. static reflections and lights.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    width: usize,
    height: usize,
    masked: Vec<bool>,
}

impl Mask {
    /// A mask with nothing masked.
    pub fn empty(width: usize, height: usize) -> Mask {
        Mask { width, height, masked: vec![false; width * height] }
    }

    /// Learn from still frames without markers: every pixel of every blob `params` finds in any frame
    /// (with no area or shape filter and no splitting, so nothing bright escapes) is masked, grown by
    /// `margin` pixels in every direction (a square), to cover the reflection's flicker and blur.
    pub fn learn<F: Frame>(frames: &[&F], params: &DetectParams, margin: usize) -> Result<Mask, DetectError> {
        let (w, h) = same_size(frames, "mask")?;
        let mut mask = Mask::empty(w, h);
        let mut p = params.clone();
        (p.min_area, p.max_area, p.min_roundness, p.min_fill, p.split_merged) = (1, u32::MAX, 0.0, 0.0, false);
        super::check_params(&p)?;
        for f in frames {
            let raw = f.samples();
            let thresholds = super::threshold_map(&p);
            let labelled = super::components::label(raw, w, h, &thresholds);
            for c in 0..labelled.count() {
                for r in labelled.runs_of(c) {
                    let (y0, y1) = ((r.y as usize).saturating_sub(margin), (r.y as usize + margin + 1).min(h));
                    let (x0, x1) = ((r.x0 as usize).saturating_sub(margin), (r.x1 as usize + margin).min(w));
                    for y in y0..y1 {
                        mask.masked[y * w + x0..y * w + x1].fill(true);
                    }
                }
            }
        }
        Ok(mask)
    }

    /// Mask (or unmask) one pixel; outside the image nothing happens.
    pub fn set(&mut self, x: usize, y: usize, masked: bool) {
        if x < self.width && y < self.height {
            self.masked[y * self.width + x] = masked;
        }
    }

    /// Whether a pixel is masked (`false` outside the image).
    pub fn is_masked(&self, x: usize, y: usize) -> bool {
        x < self.width && y < self.height && self.masked[y * self.width + x]
    }

    /// Number of masked pixels.
    pub fn count(&self) -> usize {
        self.masked.iter().filter(|&&m| m).count()
    }

    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }
}

fn to_u16<P: Sample>(v: P) -> u16 {
    let v: u32 = v.into();
    v.min(u32::from(u16::MAX)) as u16
}

fn same_size<F: Frame>(frames: &[&F], what: &str) -> Result<(usize, usize), DetectError> {
    let first = frames.first().ok_or_else(|| DetectError::NoFrames { what: what.into() })?;
    let (w, h) = dims(*first)?;
    for (i, f) in frames.iter().enumerate() {
        let (fw, fh) = dims(*f)?;
        if (fw, fh) != (w, h) {
            return Err(DetectError::SizeMismatch {
                what: format!("{what} frame {i}"),
                got_w: fw,
                got_h: fh,
                want_w: w,
                want_h: h,
            });
        }
    }
    Ok((w, h))
}

/// The values detection works on: raw minus background (saturating), 0 where masked.
pub(crate) fn prepare<P: Sample>(raw: &[P], mask: Option<&Mask>, background: Option<&Background>) -> Vec<u16> {
    let mut work: Vec<u16> = match background {
        Some(b) => raw.iter().zip(&b.level).map(|(&v, &l)| to_u16(v).saturating_sub(l)).collect(),
        None => raw.iter().map(|&v| to_u16(v)).collect(),
    };
    if let Some(m) = mask {
        for (v, &masked) in work.iter_mut().zip(&m.masked) {
            if masked {
                *v = 0;
            }
        }
    }
    work
}
