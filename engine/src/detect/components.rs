//! Connected components in one pass: each row becomes horizontal runs of foreground pixels, each run is
//! joined (union-find) to the runs of the row above that touch it with 8-connectivity, i.e. that overlap
//! it or meet it at a corner.

use super::{Moments, Sample};

/// The foreground test.
pub(crate) enum Thresholds {
    /// Foreground when strictly above.
    Fixed(u32),
    /// Foreground when strictly above `floor(local mean) + offset` (clamped at 0), the mean over the
    /// `window x window` square (odd) around the pixel, clipped at the image border.
    Adaptive {
        /// Odd side of the square.
        window: usize,
        /// Added to the mean.
        offset: i32,
    },
}

/// Sliding `window x window` sums, one row at a time: column sums over the rows in the window, then a
/// running sum along the row. O(1) per pixel, no integral image.
struct BoxSums {
    r: usize,
    col: Vec<u64>,
    sum: Vec<u64>,
    count: Vec<u64>,
}

impl BoxSums {
    fn new(w: usize, window: usize) -> Self {
        BoxSums { r: window / 2, col: vec![0; w], sum: vec![0; w], count: vec![0; w] }
    }

    /// Sums for row `y` (rows must come in order 0, 1, ..).
    fn row<P: Sample>(&mut self, work: &[P], w: usize, h: usize, y: usize) {
        let r = self.r;
        if y == 0 {
            self.col.fill(0);
            for yy in 0..(r + 1).min(h) {
                for (c, &v) in self.col.iter_mut().zip(&work[yy * w..(yy + 1) * w]) {
                    *c += u64::from(v.into());
                }
            }
        } else {
            if y + r < h {
                for (c, &v) in self.col.iter_mut().zip(&work[(y + r) * w..(y + r + 1) * w]) {
                    *c += u64::from(v.into());
                }
            }
            if y > r {
                for (c, &v) in self.col.iter_mut().zip(&work[(y - r - 1) * w..(y - r) * w]) {
                    *c -= u64::from(v.into());
                }
            }
        }
        let rows = ((y + r + 1).min(h) - y.saturating_sub(r)) as u64;
        let mut acc: u64 = self.col[..(r + 1).min(w)].iter().sum();
        for x in 0..w {
            if x > 0 {
                if x + r < w {
                    acc += self.col[x + r];
                }
                if x > r {
                    acc -= self.col[x - r - 1];
                }
            }
            self.sum[x] = acc;
            self.count[x] = rows * ((x + r + 1).min(w) - x.saturating_sub(r)) as u64;
        }
    }
}

/// A horizontal run of foreground pixels `x0 .. x1` on row `y`, with its weight sums.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Run {
    /// Row.
    pub y: u32,
    /// First column.
    pub x0: u32,
    /// One past the last column.
    pub x1: u32,
    /// Sum of weights (value minus threshold).
    sw: u64,
    /// Sum of weight times column.
    swx: u64,
    /// Where this run's per-pixel thresholds start in `Labelled::fg_thr` (adaptive thresholds only).
    toff: u32,
}

/// Components of one image: runs grouped by component, with each component's moment sums.
pub(crate) struct Labelled {
    runs: Vec<Run>,
    /// Run indices grouped by component; component `c` owns `order[start[c] .. start[c + 1]]`.
    order: Vec<u32>,
    start: Vec<u32>,
    moments: Vec<Moments>,
    /// The fixed threshold, or the thresholds of every foreground pixel, run after run (adaptive).
    fixed: u32,
    fg_thr: Vec<u32>,
}

impl Labelled {
    /// Number of components.
    pub fn count(&self) -> usize {
        self.moments.len()
    }

    /// Moment sums of component `c`.
    pub fn moments(&self, c: usize) -> Moments {
        self.moments[c]
    }

    /// The runs of component `c`, in raster order.
    pub fn runs_of(&self, c: usize) -> impl Iterator<Item = &Run> + '_ {
        let (a, b) = (self.start[c] as usize, self.start[c + 1] as usize);
        self.order[a..b].iter().map(move |&i| &self.runs[i as usize])
    }

    /// The threshold at column `x` of `run`.
    pub fn threshold_at(&self, run: &Run, x: u32) -> u32 {
        if self.fg_thr.is_empty() {
            self.fixed
        } else {
            self.fg_thr.get((run.toff + x - run.x0) as usize).copied().unwrap_or(self.fixed)
        }
    }

    /// Highest raw value over component `c`.
    pub fn peak<R: Sample>(&self, c: usize, raw: &[R], w: usize) -> u16 {
        let mut peak = 0u32;
        for run in self.runs_of(c) {
            let row = run.y as usize * w;
            for &v in &raw[row + run.x0 as usize..row + run.x1 as usize] {
                peak = peak.max(v.into());
            }
        }
        peak.min(u32::from(u16::MAX)) as u16
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    // The root is always the component's first run, so components come out in raster order.
    if ra < rb {
        parent[rb as usize] = ra;
    } else if rb < ra {
        parent[ra as usize] = rb;
    }
}

/// Background is skipped this many samples at a time (the maximum of a chunk vectorises).
const CHUNK: usize = 32;

fn row_runs_fixed<P: Sample>(row: &[P], t: u32, y: u32, runs: &mut Vec<Run>) {
    let n = row.len();
    let mut x = 0;
    while x < n {
        if x + CHUNK <= n {
            let m: u32 = row[x..x + CHUNK].iter().fold(P::default(), |m, &v| m.max(v)).into();
            if m <= t {
                x += CHUNK;
                continue;
            }
        }
        if row[x].into() > t {
            let x0 = x;
            let (mut sw, mut swx) = (0u64, 0u64);
            while x < n {
                let v: u32 = row[x].into();
                if v <= t {
                    break;
                }
                let wgt = u64::from(v - t);
                sw += wgt;
                swx += wgt * x as u64;
                x += 1;
            }
            runs.push(Run { y, x0: x0 as u32, x1: x as u32, sw, swx, toff: 0 });
        } else {
            x += 1;
        }
    }
}

/// Runs of a row under the adaptive threshold; `v > floor(S / c) + o` is tested as `(v - o) c > S`
/// (the same for integers), so only foreground pixels pay a division.
fn row_runs_adaptive<P: Sample>(
    row: &[P],
    b: &BoxSums,
    offset: i32,
    y: u32,
    runs: &mut Vec<Run>,
    fg_thr: &mut Vec<u32>,
) {
    let fg = |x: usize, v: u32| {
        let a = i64::from(v) - i64::from(offset);
        v > 0 && a > 0 && (a as u64) * b.count[x] > b.sum[x]
    };
    let n = row.len();
    let mut x = 0;
    while x < n {
        let v: u32 = row[x].into();
        if !fg(x, v) {
            x += 1;
            continue;
        }
        let (x0, toff) = (x, fg_thr.len() as u32);
        let (mut sw, mut swx) = (0u64, 0u64);
        while x < n {
            let v: u32 = row[x].into();
            if !fg(x, v) {
                break;
            }
            let t = (b.sum[x] / b.count[x].max(1)) as i64 + i64::from(offset);
            let t = t.clamp(0, i64::from(u32::MAX)) as u32;
            fg_thr.push(t);
            let wgt = u64::from(v.saturating_sub(t).max(1));
            sw += wgt;
            swx += wgt * x as u64;
            x += 1;
        }
        runs.push(Run { y, x0: x0 as u32, x1: x as u32, sw, swx, toff });
    }
}

/// Label the foreground of `work` (`w x h`, row by row) under `thresholds`.
pub(crate) fn label<P: Sample>(work: &[P], w: usize, h: usize, thresholds: &Thresholds) -> Labelled {
    let mut runs: Vec<Run> = Vec::new();
    let mut parent: Vec<u32> = Vec::new();
    let mut fg_thr: Vec<u32> = Vec::new();
    let mut boxes = match thresholds {
        Thresholds::Fixed(_) => None,
        Thresholds::Adaptive { window, offset } => Some((BoxSums::new(w, *window | 1), *offset)),
    };
    let mut prev = 0..0;
    for y in 0..h {
        let row = &work[y * w..(y + 1) * w];
        let first = runs.len();
        match (thresholds, boxes.as_mut()) {
            (Thresholds::Adaptive { .. }, Some((b, offset))) => {
                b.row(work, w, h, y);
                row_runs_adaptive(row, b, *offset, y as u32, &mut runs, &mut fg_thr);
            }
            (Thresholds::Fixed(t), _) => row_runs_fixed(row, *t, y as u32, &mut runs),
            (Thresholds::Adaptive { .. }, None) => {}
        }
        parent.extend(first as u32..runs.len() as u32);
        // Runs of both rows are sorted by column: walk them together.
        let mut j = prev.start;
        for i in first..runs.len() {
            let (cx0, cx1) = (runs[i].x0, runs[i].x1);
            // Runs above that end more than one column left of this one cannot touch it (nor the next).
            while j < prev.end && runs[j].x1 < cx0 {
                j += 1;
            }
            let mut k = j;
            // Touching with 8-connectivity: above.x0 <= cx1 (i.e. at most one column right of our end).
            while k < prev.end && runs[k].x0 <= cx1 {
                union(&mut parent, i as u32, k as u32);
                k += 1;
            }
        }
        prev = first..runs.len();
    }
    // Resolve: the root of every run has a smaller index, so one forward pass numbers the components.
    let mut comp = vec![u32::MAX; runs.len()];
    let mut moments: Vec<Moments> = Vec::new();
    for i in 0..runs.len() {
        let r = find(&mut parent, i as u32) as usize;
        let c = if r == i {
            moments.push(Moments::default());
            (moments.len() - 1) as u32
        } else {
            comp[r]
        };
        comp[i] = c;
        let run = &runs[i];
        moments[c as usize].add_run(u64::from(run.y), u64::from(run.x0), u64::from(run.x1), run.sw, run.swx);
    }
    // Group run indices by component (counting sort keeps raster order inside each component).
    let mut start = vec![0u32; moments.len() + 1];
    for &c in &comp {
        start[c as usize + 1] += 1;
    }
    for c in 0..moments.len() {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; runs.len()];
    for (i, &c) in comp.iter().enumerate() {
        order[fill[c as usize] as usize] = i as u32;
        fill[c as usize] += 1;
    }
    let fixed = if let Thresholds::Fixed(t) = thresholds { *t } else { 0 };
    Labelled { runs, order, start, moments, fixed, fg_thr }
}
