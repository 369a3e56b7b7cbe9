//! Splitting of merged markers: a watershed over the blob's weights (value minus threshold), flooded from
//! the brightest pixel down. Each local maximum starts a basin; when two basins meet at a pixel of weight
//! `s`, the lower one (peak `p`) survives as a separate marker only if the valley is deep enough,
//! `p - s >= max(split_min_depth, split_depth * p)`; otherwise it is noise on the higher one and merges
//! into it. A single round or elliptical marker has one maximum (up to noise, which the depth test
//! absorbs), so it is never split, whatever its shape.
//!
//! The parts' centres: the basins start a Gaussian-mixture deblending of the pixels (see [`deblend`]),
//! which starts a least-squares fit of one round Gaussian profile per part ([`fit_profiles`]); its
//! centres are the parts' centroids (within 0.025 px of the truth for touching markers in the tests).

use super::components::Labelled;
use super::{DetectParams, Moments, Sample};

const NONE: u32 = u32::MAX;

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

/// The parts of component `comp`, or `None` when it is one marker.
pub(crate) fn split<P: Sample, R: Sample>(
    labelled: &Labelled,
    comp: usize,
    work: &[P],
    raw: &[R],
    w: usize,
    params: &DetectParams,
) -> Option<Vec<Part>> {
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (u32::MAX, 0u32, u32::MAX, 0u32);
    for r in labelled.runs_of(comp) {
        xmin = xmin.min(r.x0);
        xmax = xmax.max(r.x1 - 1);
        ymin = ymin.min(r.y);
        ymax = ymax.max(r.y);
    }
    let (bw, bh) = ((xmax - xmin + 1) as usize, (ymax - ymin + 1) as usize);
    // The blob's pixels: (weight, index in the bounding box), and each one's threshold.
    let mut thr_local = vec![0u32; bw * bh];
    let mut pixels: Vec<(u32, u32)> = Vec::new();
    for r in labelled.runs_of(comp) {
        for x in r.x0..r.x1 {
            let g = r.y as usize * w + x as usize;
            let v: u32 = work[g].into();
            let t = labelled.threshold_at(r, x);
            let wv = v.saturating_sub(t).max(1);
            let l = (r.y - ymin) as usize * bw + (x - xmin) as usize;
            thr_local[l] = t;
            pixels.push((wv, l as u32));
        }
    }
    // Brightest first; ties in raster order, so the result does not depend on the sort algorithm.
    pixels.sort_unstable_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));

    let mut label = vec![NONE; bw * bh];
    let mut parent: Vec<u32> = Vec::new();
    let mut peak: Vec<u32> = Vec::new();
    let mut roots: Vec<u32> = Vec::with_capacity(8);
    let min_depth = |p: u32| f64::from(params.split_min_depth).max(params.split_depth * f64::from(p));
    for &(wv, l) in &pixels {
        let (lx, ly) = ((l as usize % bw) as isize, (l as usize / bw) as isize);
        roots.clear();
        for dy in -1..=1isize {
            for dx in -1..=1isize {
                let (nx, ny) = (lx + dx, ly + dy);
                if (dx, dy) == (0, 0) || nx < 0 || ny < 0 || nx >= bw as isize || ny >= bh as isize {
                    continue;
                }
                let nl = label[ny as usize * bw + nx as usize];
                if nl != NONE {
                    let r = find(&mut parent, nl);
                    if !roots.contains(&r) {
                        roots.push(r);
                    }
                }
            }
        }
        if roots.is_empty() {
            parent.push(parent.len() as u32);
            peak.push(wv);
            label[l as usize] = (parent.len() - 1) as u32;
            continue;
        }
        roots.sort_unstable_by(|a, b| peak[*b as usize].cmp(&peak[*a as usize]).then(a.cmp(b)));
        let elder = roots[0];
        for &r in &roots[1..] {
            let p = peak[r as usize];
            if f64::from(p - wv) < min_depth(p) {
                parent[r as usize] = elder;
            }
        }
        label[l as usize] = elder;
    }

    // Parts: final basins. Small ones (noise spikes that passed the depth test) join a touching big one.
    let mut size = vec![0u32; parent.len()];
    for &(_, l) in &pixels {
        let r = find(&mut parent, label[l as usize]);
        size[r as usize] += 1;
    }
    let big = |s: u32| s >= params.split_min_part;
    for _ in 0..4 {
        let mut changed = false;
        for &(_, l) in &pixels {
            let r = find(&mut parent, label[l as usize]);
            if big(size[r as usize]) {
                continue;
            }
            let (lx, ly) = ((l as usize % bw) as isize, (l as usize / bw) as isize);
            let mut target = NONE;
            for (dx, dy) in [(-1isize, 0isize), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1)] {
                let (nx, ny) = (lx + dx, ly + dy);
                if nx < 0 || ny < 0 || nx >= bw as isize || ny >= bh as isize {
                    continue;
                }
                let nl = label[ny as usize * bw + nx as usize];
                if nl != NONE {
                    let nr = find(&mut parent, nl);
                    if nr != r && big(size[nr as usize]) {
                        target = nr;
                        break;
                    }
                }
            }
            if target != NONE {
                parent[r as usize] = target;
                size[target as usize] += size[r as usize];
                size[r as usize] = 0;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut part_of = vec![NONE; parent.len()];
    let mut parts: Vec<Part> = Vec::new();
    let mut member: Vec<u32> = Vec::with_capacity(pixels.len());
    for &(wv, l) in &pixels {
        let r = find(&mut parent, label[l as usize]) as usize;
        if !big(size[r]) {
            // A small part left over (only small parts around it): not a clean split.
            return None;
        }
        if part_of[r] == NONE {
            part_of[r] = parts.len() as u32;
            parts.push(Part { moments: Moments::default(), peak: 0, centre: (0.0, 0.0) });
        }
        let (lx, ly) = (l as usize % bw, l as usize / bw);
        let (gx, gy) = (lx + xmin as usize, ly + ymin as usize);
        let part = &mut parts[part_of[r] as usize];
        part.moments.add_pixel(gx as u64, gy as u64, u64::from(wv));
        let v: u32 = raw[gy * w + gx].into();
        part.peak = part.peak.max(v.min(u32::from(u16::MAX)) as u16);
        member.push(part_of[r]);
    }
    if parts.len() < 2 {
        return None;
    }
    // The local background: median of the ring two pixels outside the bounding box. Deblending needs
    // each pixel's value above it (`u`) and the threshold's height above it (`tau`).
    let h = work.len() / w.max(1);
    let mut ring: Vec<u32> = Vec::new();
    let (rx0, ry0) = (xmin as isize - 2, ymin as isize - 2);
    let (rx1, ry1) = (xmax as isize + 2, ymax as isize + 2);
    for x in rx0..=rx1 {
        for y in [ry0, ry1] {
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                ring.push(work[y as usize * w + x as usize].into());
            }
        }
    }
    for y in ry0 + 1..ry1 {
        for x in [rx0, rx1] {
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                ring.push(work[y as usize * w + x as usize].into());
            }
        }
    }
    let bg = if ring.is_empty() {
        0
    } else {
        let mid = ring.len() / 2;
        *ring.select_nth_unstable(mid).1
    };
    let pts: Vec<Px> = pixels
        .iter()
        .map(|&(wv, l)| {
            let (gx, gy) = ((l as usize % bw) + xmin as usize, (l as usize / bw) + ymin as usize);
            let tau = f64::from(thr_local[l as usize].saturating_sub(bg));
            Px { x: gx as f64, y: gy as f64, u: f64::from(wv) + tau, tau }
        })
        .collect();
    // Watershed centroids, kept should deblending fail.
    for part in parts.iter_mut() {
        let b = part.moments.blob(part.peak);
        part.centre = (b.x, b.y);
    }
    deblend(&pts, &member, &mut parts);
    Some(parts)
}

/// A split part: its basin's moment sums (area, shape), raw peak, and deblended centroid.
pub(crate) struct Part {
    /// Moment sums of the basin's pixels.
    pub moments: Moments,
    /// Highest raw value in the basin.
    pub peak: u16,
    /// Centroid after deblending.
    pub centre: (f64, f64),
}

/// A blob pixel for deblending: position, value above the local background, threshold above it.
struct Px {
    x: f64,
    y: f64,
    u: f64,
    tau: f64,
}

/// Weighted mean and (inverse) covariance and amplitude of the pixels under weights `f`:
/// `[mean x, mean y, inverse xx, inverse yy, inverse xy, amplitude]`.
fn gaussian_of(pts: &[Px], f: impl Fn(usize) -> f64) -> Option<[f64; 6]> {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (i, p) in pts.iter().enumerate() {
        let q = f(i);
        s += q;
        sx += q * p.x;
        sy += q * p.y;
    }
    if s <= 0.0 {
        return None;
    }
    let (mx, my) = (sx / s, sy / s);
    let (mut cxx, mut cyy, mut cxy) = (0.0, 0.0, 0.0);
    for (i, p) in pts.iter().enumerate() {
        let q = f(i);
        cxx += q * (p.x - mx) * (p.x - mx);
        cyy += q * (p.y - my) * (p.y - my);
        cxy += q * (p.x - mx) * (p.y - my);
    }
    // Each pixel is a unit square: at least 1/12 of variance, which keeps the covariance invertible.
    let (cxx, cyy, cxy) = (cxx / s + 1.0 / 12.0, cyy / s + 1.0 / 12.0, cxy / s);
    let det = cxx * cyy - cxy * cxy;
    if det <= 0.0 {
        return None;
    }
    Some([mx, my, cyy / det, cxx / det, -cxy / det, s / (2.0 * std::f64::consts::PI * det.sqrt())])
}

/// Deblending: the watershed cuts each marker's tail off beyond the valley and hands it the other's,
/// which pulls both centroids towards each other by a few tenths of a pixel. Instead each pixel's value
/// above the local background, `u`, is shared among the parts in proportion to each part's Gaussian
/// model (mean and covariance of its share, amplitude from its total), iterated: expectation-maximisation
/// of a Gaussian mixture, started from the watershed basins. A part's centroid then weighs its share
/// minus the threshold's height, `(share * u - tau)+`: the same weights, value minus threshold, as an
/// isolated marker gets, so a split marker's centroid has the same (small) bias as a lone one.
fn deblend(pts: &[Px], member: &[u32], parts: &mut [Part]) {
    let k = parts.len();
    let mut share = vec![0.0f64; pts.len() * k];
    for (i, &m) in member.iter().enumerate() {
        share[i * k + m as usize] = 1.0;
    }
    for _ in 0..10 {
        let mut models = Vec::with_capacity(k);
        for j in 0..k {
            match gaussian_of(pts, |i| pts[i].u * share[i * k + j]) {
                Some(g) => models.push(g),
                None => return,
            }
        }
        for (i, p) in pts.iter().enumerate() {
            let mut total = 0.0;
            for (j, g) in models.iter().enumerate() {
                let (dx, dy) = (p.x - g[0], p.y - g[1]);
                let q = g[5] * (-0.5 * (g[2] * dx * dx + g[3] * dy * dy + 2.0 * g[4] * dx * dy)).exp();
                share[i * k + j] = q;
                total += q;
            }
            for j in 0..k {
                share[i * k + j] = if total > 0.0 {
                    share[i * k + j] / total
                } else if member[i] as usize == j {
                    1.0
                } else {
                    0.0
                };
            }
        }
    }
    let mut init = Vec::with_capacity(k);
    for (j, part) in parts.iter_mut().enumerate() {
        if let Some(g) = gaussian_of(pts, |i| (pts[i].u * share[i * k + j] - pts[i].tau).max(0.0)) {
            part.centre = (g[0], g[1]);
        }
        // Start of the profile fit: this centre, the share's spread (mean of the two variances) and
        // the part's highest value above the background.
        let g = gaussian_of(pts, |i| pts[i].u * share[i * k + j]);
        let var = g.map_or(1.0, |g| 0.5 * (g[3] + g[2]) / (g[2] * g[3] - g[4] * g[4]));
        let amp = pts.iter().enumerate().map(|(i, p)| p.u * share[i * k + j]).fold(0.0, f64::max);
        init.push([part.centre.0, part.centre.1, 0.5 * var.max(0.1).ln(), amp]);
    }
    if let Some(fit) = fit_profiles(pts, &init) {
        for (part, f) in parts.iter_mut().zip(&fit) {
            part.centre = (f[0], f[1]);
        }
    }
}

/// Least-squares fit (Levenberg-Marquardt) of `u = sum_k A_k exp(-|p - c_k|^2 / (2 s_k^2))` to the
/// blob's pixels, from `init` (`[cx, cy, ln s, A]` per part). Unlike moments, a profile fit is not
/// biased by where the blob is cut off (the threshold) nor by the other marker's light, so it gives the
/// centres of markers closer than the watershed and moments can separate. `None` when it does not
/// converge to a sane answer (centres apart, inside the blob's box, positive sizes); then the
/// deblended moments stand.
fn fit_profiles(pts: &[Px], init: &[[f64; 4]]) -> Option<Vec<[f64; 4]>> {
    use nalgebra::{DMatrix, DVector};
    let k = init.len();
    let n = 4 * k;
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in pts {
        (x0, x1, y0, y1) = (x0.min(p.x), x1.max(p.x), y0.min(p.y), y1.max(p.y));
    }
    let mut theta: Vec<f64> = init.iter().flatten().copied().collect();
    let residuals = |t: &[f64], jac: Option<&mut DMatrix<f64>>| -> DVector<f64> {
        let mut r = DVector::zeros(pts.len());
        let mut jac = jac;
        for (i, p) in pts.iter().enumerate() {
            let mut m = 0.0;
            for j in 0..k {
                let (cx, cy, ls, a) = (t[4 * j], t[4 * j + 1], t[4 * j + 2], t[4 * j + 3]);
                let s2 = (2.0 * ls).exp();
                let (dx, dy) = (p.x - cx, p.y - cy);
                let d2 = dx * dx + dy * dy;
                let e = (-0.5 * d2 / s2).exp();
                m += a * e;
                if let Some(jm) = jac.as_deref_mut() {
                    // Derivatives of the residual u - model.
                    jm[(i, 4 * j)] = -a * e * dx / s2;
                    jm[(i, 4 * j + 1)] = -a * e * dy / s2;
                    jm[(i, 4 * j + 2)] = -a * e * d2 / s2;
                    jm[(i, 4 * j + 3)] = -e;
                }
            }
            r[i] = p.u - m;
        }
        r
    };
    let mut jac = DMatrix::zeros(pts.len(), n);
    let mut r = residuals(&theta, Some(&mut jac));
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    for _ in 0..50 {
        let jtj = jac.transpose() * &jac;
        let g = jac.transpose() * &r;
        let mut a = jtj.clone();
        for d in 0..n {
            a[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
        }
        let Some(step) = a.lu().solve(&(-g)) else { break };
        let trial: Vec<f64> = theta.iter().zip(step.iter()).map(|(t, s)| t + s).collect();
        let r_trial = residuals(&trial, None);
        let c_trial = r_trial.norm_squared();
        if c_trial.is_finite() && c_trial < cost {
            let small = step.iter().map(|s| s.abs()).fold(0.0, f64::max) < 1e-7;
            theta = trial;
            cost = c_trial;
            r = residuals(&theta, Some(&mut jac));
            lambda = (lambda * 0.3).max(1e-9);
            if small {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    let fit: Vec<[f64; 4]> = theta.chunks_exact(4).map(|c| [c[0], c[1], c[2].exp(), c[3]]).collect();
    let sane = fit.iter().all(|f| {
        f.iter().all(|v| v.is_finite())
            && (x0..=x1).contains(&f[0])
            && (y0..=y1).contains(&f[1])
            && f[2] > 0.2
            && f[2] < (x1 - x0).max(y1 - y0) + 1.0
            && f[3] > 0.0
    });
    let apart = (0..k).all(|a| (a + 1..k).all(|b| (fit[a][0] - fit[b][0]).hypot(fit[a][1] - fit[b][1]) > 1.0));
    (sane && apart).then_some(fit)
}
