use super::*;
use crate::image::{GrayImage, GrayImage16};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

/// A marker: centre (pixel-centre convention), Gaussian sigma along x and y, peak amplitude.
#[derive(Debug, Clone, Copy)]
struct Marker {
    x: f64,
    y: f64,
    sx: f64,
    sy: f64,
    amp: f64,
}

/// Noise-free float image: background `bg(x, y)` plus markers, each pixel the mean of the profile over
/// its square (8 x 8 supersampling).
fn render_f(w: usize, h: usize, bg: impl Fn(usize, usize) -> f64, markers: &[Marker]) -> Vec<f64> {
    let mut img: Vec<f64> = (0..w * h).map(|i| bg(i % w, i / w)).collect();
    const S: usize = 8;
    for m in markers {
        let rx = (6.0 * m.sx).ceil() as isize;
        let ry = (6.0 * m.sy).ceil() as isize;
        let (cx, cy) = (m.x.round() as isize, m.y.round() as isize);
        for py in (cy - ry).max(0)..(cy + ry + 1).min(h as isize) {
            for px in (cx - rx).max(0)..(cx + rx + 1).min(w as isize) {
                let mut acc = 0.0;
                for sy in 0..S {
                    for sx in 0..S {
                        let x = px as f64 - 0.5 + (sx as f64 + 0.5) / S as f64;
                        let y = py as f64 - 0.5 + (sy as f64 + 0.5) / S as f64;
                        let (dx, dy) = ((x - m.x) / m.sx, (y - m.y) / m.sy);
                        acc += (-0.5 * (dx * dx + dy * dy)).exp();
                    }
                }
                img[py as usize * w + px as usize] += m.amp * acc / (S * S) as f64;
            }
        }
    }
    img
}

fn quantise(f: &[f64], w: usize, h: usize, noise: f64, rng: &mut Pcg64) -> GrayImage {
    let n = Normal::new(0.0, noise.max(1e-12)).unwrap();
    let data = f
        .iter()
        .map(|&v| {
            let v = if noise > 0.0 { v + n.sample(rng) } else { v };
            v.round().clamp(0.0, 255.0) as u8
        })
        .collect();
    GrayImage { width: w, height: h, data }
}

/// `n` markers with diameters (4 sigma) 3..12 px at random sub-pixel positions, at least `gap` px apart.
fn random_markers(n: usize, w: usize, h: usize, amp: (f64, f64), rng: &mut Pcg64) -> Vec<Marker> {
    let mut out: Vec<Marker> = Vec::new();
    while out.len() < n {
        let d: f64 = rng.gen_range(3.0..12.0);
        let s = d / 4.0;
        let x = rng.gen_range(20.0..w as f64 - 20.0);
        let y = rng.gen_range(20.0..h as f64 - 20.0);
        // Apart by more than both markers' 6-sigma reach: no overlap at all.
        if out.iter().all(|m| (m.x - x).hypot(m.y - y) > 6.0 * (m.sx + s) + 2.0) {
            out.push(Marker { x, y, sx: s, sy: s, amp: rng.gen_range(amp.0..amp.1) });
        }
    }
    out
}

fn params(t: u16) -> DetectParams {
    DetectParams { threshold: Threshold::Fixed(t), min_area: 1, ..DetectParams::default() }
}

/// Nearest blob to each marker, and the blobs matched by none.
fn match_blobs<'a>(markers: &[Marker], blobs: &'a [Blob]) -> Vec<&'a Blob> {
    assert_eq!(blobs.len(), markers.len(), "one blob per marker, nothing else: {blobs:?}");
    markers
        .iter()
        .map(|m| {
            blobs.iter().min_by(|a, b| (a.x - m.x).hypot(a.y - m.y).total_cmp(&(b.x - m.x).hypot(b.y - m.y))).unwrap()
        })
        .collect()
}

#[test]
fn single_pixels_and_pairs_follow_the_pixel_centre_convention() {
    let mut img = GrayImage::filled(10, 8, 0);
    img.data[4 * 10 + 3] = 200;
    let b = detect(&img, &params(50), None, None).unwrap();
    assert_eq!(b.len(), 1);
    // Exact: one pixel, its centre.
    assert_eq!((b[0].x, b[0].y, b[0].area, b[0].peak), (3.0, 4.0, 1, 200));
    assert!((b[0].roundness - 1.0).abs() < 1e-12, "a pixel square is round: {}", b[0].roundness);

    // A 2 x 1 pair, the right one twice as bright above the threshold: x = (3*50 + 4*100)/150.
    img.data[4 * 10 + 4] = 150;
    img.data[4 * 10 + 3] = 100;
    let b = detect(&img, &params(50), None, None).unwrap();
    assert_eq!(b.len(), 1);
    assert!((b[0].x - 550.0 / 150.0).abs() < 1e-12 && (b[0].y - 4.0).abs() < 1e-12, "{b:?}");
    // A 2 x 1 rectangle: sqrt(var_y / var_x) = sqrt((1/12) / (1/4 + 1/12)) = 0.5.
    assert!((b[0].roundness - 0.5).abs() < 1e-12, "{}", b[0].roundness);
}

#[test]
fn eight_connectivity_and_late_merges() {
    // Diagonal neighbours join (8-connectivity); a U joins its two arms only at the bottom row, after
    // they were separate runs for several rows.
    let mut img = GrayImage::filled(20, 12, 0);
    for i in 0..5 {
        img.data[(1 + i) * 20 + 1 + i] = 255; // diagonal line
    }
    for y in 2..9 {
        img.data[y * 20 + 10] = 255;
        img.data[y * 20 + 16] = 255;
    }
    for x in 10..17 {
        img.data[9 * 20 + x] = 255;
    }
    let b = detect(&img, &params(128), None, None).unwrap();
    assert_eq!(b.len(), 2, "{b:?}");
    let areas: Vec<u32> = b.iter().map(|b| b.area).collect();
    assert!(areas.contains(&5) && areas.contains(&(7 + 7 + 7)), "{areas:?}");
    // Corner pixels touching only at a corner of a run one column beyond: (x1 == x0 of the next row).
    let mut img = GrayImage::filled(8, 4, 0);
    img.data[8 + 1] = 255;
    img.data[8 + 2] = 255;
    img.data[2 * 8 + 3] = 255;
    img.data[2 * 8 + 5] = 255; // two columns away from (2, 1): separate
    assert_eq!(detect(&img, &params(128), None, None).unwrap().len(), 2);
}

#[test]
fn roundness_of_discs_and_ellipses() {
    // Binary discs and ellipses: roundness = b / a up to the pixel grid (1 - 2 % for a >= 10 px).
    for (a, b) in [(12.0, 12.0), (20.0, 10.0), (30.0, 6.0)] {
        let (w, h) = (100usize, 60usize);
        let mut img = GrayImage::filled(w, h, 0);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = ((x as f64 - 50.3) / a, (y as f64 - 30.6) / b);
                if dx * dx + dy * dy <= 1.0 {
                    img.data[y * w + x] = 200;
                }
            }
        }
        let p = DetectParams { split_merged: false, ..params(100) };
        let blobs = detect(&img, &p, None, None).unwrap();
        assert_eq!(blobs.len(), 1);
        let r = blobs[0].roundness;
        // Pixelisation of the outline changes the moments by ~1/(2 b): 2 % at b = 6.
        assert!((r - b / a).abs() < 0.02 * (b / a) + 0.01, "a {a} b {b}: roundness {r}");
        // Fill of a digital ellipse is 1 to within its outline pixelisation.
        let m = {
            let t = threshold_map(&p);
            components::label(&img.data, w, h, &t).moments(0)
        };
        assert!((m.fill() - 1.0).abs() < 0.03, "fill {}", m.fill());
    }
}

/// Centroids of bright noise-free Gaussian markers 3-12 px across (4 sigma) at random sub-pixel
/// positions: the only errors are the pixel grid (supersampled, so negligible), 8-bit rounding and the
/// truncation at the threshold.
#[test]
fn gaussian_markers_without_noise() {
    let mut rng = Pcg64::seed_from_u64(11);
    let (w, h) = (640, 480);
    let markers = random_markers(30, w, h, (150.0, 240.0), &mut rng);
    let f = render_f(w, h, |_, _| 12.0, &markers);
    let img = quantise(&f, w, h, 0.0, &mut rng);
    let blobs = detect(&img, &params(40), None, None).unwrap();
    let matched = match_blobs(&markers, &blobs);
    let mut worst: f64 = 0.0;
    for (m, b) in markers.iter().zip(&matched) {
        let e = (b.x - m.x).hypot(b.y - m.y);
        worst = worst.max(e);
        // The weighted centroid's tolerance, 0.05 px, from the brief; measured worst below.
        assert!(e < 0.05, "marker {m:?}: blob {b:?}, error {e}");
        // Area: pixels where amp * exp(-r^2 / 2 s^2) > 40 - 12, a disc of radius s sqrt(2 ln(amp / 28)),
        // +-(perimeter + 2) pixels for the outline's pixelisation.
        let r = m.sx * (2.0 * (m.amp / 28.0).ln()).sqrt();
        let expect = std::f64::consts::PI * r * r;
        let slack = 2.0 * std::f64::consts::PI * r + 2.0;
        assert!((f64::from(b.area) - expect).abs() < slack, "area {} vs {expect:.1} ({m:?})", b.area);
        // Round markers: roundness near 1 (small ones are a few pixels, hence 0.8).
        assert!(b.roundness > 0.8, "{b:?}");
        assert!(u16::from(img.get(m.x.round() as usize, m.y.round() as usize).unwrap()) <= b.peak);
    }
    println!("noise-free Gaussian markers: worst centroid error {worst:.4} px over {}", markers.len());
}

/// With sensor noise sigma_n the weighted centroid has, to first order, the standard deviation
/// sigma_x = sigma_n sqrt(sum (x_i - x)^2) / sum w_i over the blob's pixels (each pixel's noise moves the
/// centroid by its lever arm over the total weight). The test computes this per marker from the
/// noise-free truth and checks the errors against it.
#[test]
fn gaussian_markers_with_noise_meet_the_theoretical_precision() {
    let mut rng = Pcg64::seed_from_u64(12);
    let (w, h) = (640, 480);
    let (bg, noise, t) = (12.0, 3.0, 45u16);
    let markers = random_markers(40, w, h, (60.0, 220.0), &mut rng);
    let f = render_f(w, h, |_, _| bg, &markers);
    let mut sum_z2 = 0.0;
    let mut count = 0usize;
    let mut worst_z: f64 = 0.0;
    for trial in 0..10 {
        let img = quantise(&f, w, h, noise, &mut rng);
        let blobs = detect(&img, &params(t), None, None).unwrap();
        // Threshold 45 is 11 noise sigmas above the background: no false blobs.
        let matched = match_blobs(&markers, &blobs);
        for (m, b) in markers.iter().zip(&matched) {
            // Theoretical sigma from the truth: pixels above the threshold in the noise-free image.
            let (mut sw, mut sxx, mut syy) = (0.0, 0.0, 0.0);
            let r = (6.0 * m.sx) as isize;
            for py in (m.y as isize - r)..=(m.y as isize + r) {
                for px in (m.x as isize - r)..=(m.x as isize + r) {
                    let v = f[py as usize * w + px as usize];
                    if v > f64::from(t) {
                        sw += v - f64::from(t);
                        sxx += (px as f64 - m.x).powi(2);
                        syy += (py as f64 - m.y).powi(2);
                    }
                }
            }
            let q = (noise * noise + 1.0 / 12.0).sqrt(); // noise plus 8-bit rounding
            let (sigx, sigy) = (q * sxx.sqrt() / sw, q * syy.sqrt() / sw);
            // The truncation bias of the noise-free test (< 0.05 px, typically < 0.01) adds in quadrature.
            let zx = (b.x - m.x) / sigx.hypot(0.01);
            let zy = (b.y - m.y) / sigy.hypot(0.01);
            sum_z2 += zx * zx + zy * zy;
            count += 2;
            worst_z = worst_z.max(zx.abs()).max(zy.abs());
            if trial == 0 && count <= 6 {
                println!("marker amp {:.0} d {:.1}: sigma_theory ({sigx:.4}, {sigy:.4}) px", m.amp, 4.0 * m.sx);
            }
        }
    }
    let rms_z = (sum_z2 / count as f64).sqrt();
    println!("noisy markers: rms error / theoretical sigma = {rms_z:.3}, worst |z| = {worst_z:.2} over {count}");
    // Normalised errors should have unit RMS; 1.3 allows for the threshold (the blob's pixel set moves
    // with the noise, which the first-order formula ignores) and 800 samples (RMS +-2.5 %).
    assert!(rms_z < 1.3, "rms z {rms_z}");
    // Worst of 800 normal draws: |z| < 4.5 but for a 1-in-1000 chance.
    assert!(worst_z < 4.5 * 1.3, "worst z {worst_z}");
}

#[test]
fn sixteen_bit_images_give_the_same_centroids() {
    let mut rng = Pcg64::seed_from_u64(13);
    let (w, h) = (200, 160);
    let markers = random_markers(6, w, h, (150.0, 240.0), &mut rng);
    let f = render_f(w, h, |_, _| 12.0, &markers);
    let img8 = quantise(&f, w, h, 0.0, &mut rng);
    let img16 = GrayImage16 {
        width: w,
        height: h,
        bit_depth: 16,
        data: img8.data.iter().map(|&v| u16::from(v) * 257).collect(),
    };
    let a = detect(&img8, &params(40), None, None).unwrap();
    let p16 = DetectParams { split_min_depth: 8 * 257, ..params(40 * 257 + 128) };
    let b = detect(&img16, &p16, None, None).unwrap();
    assert_eq!(a.len(), 6);
    assert_eq!(a.len(), b.len());
    for (a, b) in a.iter().zip(&b) {
        // Threshold 40*257+128 on v*257 weighs (v - 40.5) * 257 instead of v - 40: 0.5 grey level, a
        // shift of a few thousandths of a pixel.
        assert!((a.x - b.x).abs() < 0.01 && (a.y - b.y).abs() < 0.01, "{a:?} {b:?}");
        assert_eq!(a.area, b.area);
        assert_eq!(u32::from(b.peak), u32::from(a.peak) * 257);
    }
}

/// Two touching markers (4-sigma discs meeting, and a closer pair) split in two with centroids near the
/// truth; an elliptical marker of the same overall size, and a round one, do not split.
#[test]
fn merged_markers_split_single_ones_do_not() {
    let (w, h) = (120, 80);
    let mut rng = Pcg64::seed_from_u64(14);
    for sep_sigmas in [4.0, 3.0] {
        for trial in 0..4 {
            let s = 2.0 + 0.25 * trial as f64;
            let angle: f64 = rng.gen_range(0.0..std::f64::consts::PI);
            let (cx, cy) = (60.0 + rng.gen_range(-0.5..0.5), 40.0 + rng.gen_range(-0.5..0.5));
            let d = sep_sigmas * s / 2.0;
            let a = Marker { x: cx + d * angle.cos(), y: cy + d * angle.sin(), sx: s, sy: s, amp: 200.0 };
            let b = Marker { x: cx - d * angle.cos(), y: cy - d * angle.sin(), sx: s, sy: s, amp: 170.0 };
            let img = quantise(&render_f(w, h, |_, _| 10.0, &[a, b]), w, h, 2.0, &mut rng);
            let blobs = detect(&img, &params(30), None, None).unwrap();
            assert_eq!(blobs.len(), 2, "sep {sep_sigmas} sigma, s {s}: {blobs:?}");
            let unsplit = detect(&img, &DetectParams { split_merged: false, ..params(30) }, None, None).unwrap();
            assert_eq!(unsplit.len(), 1, "they do touch above the threshold");
            for m in [a, b] {
                let e = blobs.iter().map(|b| (b.x - m.x).hypot(b.y - m.y)).fold(f64::INFINITY, f64::min);
                println!("split sep {sep_sigmas} sigma s {s}: error {e:.4} px");
                // The profile fit after the watershed: no bias left from the other marker's light; noise 2
                // on these markers gives a centroid sigma of ~0.01 px (measured worst 0.025 px over the
                // 16 markers), so 0.05 px, the noise-free single-marker tolerance.
                assert!(e < 0.05, "sep {sep_sigmas}: marker {m:?} nearest blob {e} px away: {blobs:?}");
            }
        }
    }
    // Elliptical (sigma 5 x 1.5, as long as the pair) and round, with noise: one blob each.
    for (sx, sy) in [(5.0, 1.5), (1.5, 5.0), (3.0, 3.0), (6.0, 6.0)] {
        for _ in 0..5 {
            let m = Marker { x: 60.2, y: 40.7, sx, sy, amp: 200.0 };
            let img = quantise(&render_f(w, h, |_, _| 10.0, &[m]), w, h, 2.0, &mut rng);
            let blobs = detect(&img, &params(30), None, None).unwrap();
            assert_eq!(blobs.len(), 1, "{sx}x{sy}: {blobs:?}");
        }
    }
    // A flat saturated bar (no intensity structure, as in the OpenCV sample) stays whole too.
    let mut img = GrayImage::filled(w, h, 0);
    for y in 30..40 {
        for x in 20..90 {
            img.data[y * w + x] = 255;
        }
    }
    assert_eq!(detect(&img, &params(30), None, None).unwrap().len(), 1);
}

/// A static bright gradient and a static reflection: a fixed threshold finds them, the learned
/// background (median of noisy still frames) removes them and leaves the markers.
#[test]
fn background_removes_static_gradient_and_reflection() {
    let (w, h) = (320, 240);
    let mut rng = Pcg64::seed_from_u64(15);
    let reflection = Marker { x: 250.3, y: 60.8, sx: 3.0, sy: 2.0, amp: 180.0 };
    let bg = |x: usize, _y: usize| 10.0 + 140.0 * x as f64 / w as f64; // 10 .. 150
    let still = render_f(w, h, bg, &[reflection]);
    let frames: Vec<GrayImage> = (0..7).map(|_| quantise(&still, w, h, 2.0, &mut rng)).collect();
    let refs: Vec<&GrayImage> = frames.iter().collect();
    let background = Background::learn(&refs, BackgroundMethod::Median).unwrap();
    let markers = [
        Marker { x: 40.4, y: 50.2, sx: 1.5, sy: 1.5, amp: 120.0 },
        Marker { x: 200.7, y: 180.1, sx: 2.0, sy: 2.0, amp: 120.0 },
        Marker { x: 290.2, y: 120.6, sx: 1.0, sy: 1.0, amp: 120.0 },
    ];
    let mut all = markers.to_vec();
    all.push(reflection);
    let frame = quantise(&render_f(w, h, bg, &all), w, h, 2.0, &mut rng);
    let p = DetectParams { min_area: 3, ..params(40) };
    // Without the background: the right part of the gradient (above 40) is one huge blob.
    let raw = detect(&frame, &DetectParams { max_area: u32::MAX, ..p.clone() }, None, None).unwrap();
    assert!(raw.iter().any(|b| b.area > 10_000), "{raw:?}");
    let blobs = detect(&frame, &p, None, Some(&background)).unwrap();
    let matched = match_blobs(&markers, &blobs);
    for (m, b) in markers.iter().zip(matched) {
        // Median of 7 frames with noise 2 leaves ~1 grey level of noise in the background: centroid
        // errors of a few hundredths of a pixel; 0.1 px allows for it.
        assert!((b.x - m.x).hypot(b.y - m.y) < 0.1, "{m:?} {b:?}");
        // Peak is the raw value (gradient + marker), not the background-subtracted one.
        assert!(f64::from(b.peak) > bg(m.x as usize, 0) + 0.8 * m.amp, "{b:?}");
    }
    // Max background works as well.
    let bmax = Background::learn(&refs, BackgroundMethod::Max).unwrap();
    assert_eq!(detect(&frame, &p, None, Some(&bmax)).unwrap().len(), markers.len());
}

/// A reflection learned into the mask from a still frame is gone from later frames; markers stay,
/// including one next to the reflection outside the margin.
#[test]
fn mask_removes_a_learned_reflection() {
    let (w, h) = (320, 240);
    let mut rng = Pcg64::seed_from_u64(16);
    let reflections = [
        Marker { x: 100.5, y: 100.5, sx: 2.5, sy: 2.5, amp: 230.0 },
        Marker { x: 250.0, y: 30.0, sx: 6.0, sy: 1.2, amp: 150.0 },
    ];
    let still = quantise(&render_f(w, h, |_, _| 10.0, &reflections), w, h, 2.0, &mut rng);
    let p = DetectParams { min_area: 3, ..params(40) };
    let mask = Mask::learn(&[&still], &p, 3).unwrap();
    assert!(mask.is_masked(100, 100) && mask.is_masked(250, 30) && !mask.is_masked(10, 10));
    let markers = [
        Marker { x: 130.3, y: 100.2, sx: 2.0, sy: 2.0, amp: 200.0 },
        Marker { x: 60.8, y: 200.1, sx: 1.5, sy: 1.5, amp: 200.0 },
    ];
    let mut all = markers.to_vec();
    all.extend(reflections);
    let frame = quantise(&render_f(w, h, |_, _| 10.0, &all), w, h, 2.0, &mut rng);
    assert_eq!(detect(&frame, &p, None, None).unwrap().len(), 4);
    let blobs = detect(&frame, &p, Some(&mask), None).unwrap();
    let matched = match_blobs(&markers, &blobs);
    for (m, b) in markers.iter().zip(matched) {
        // Noise 2 on bright markers: centroid sigma ~0.005 px; 0.05 px as the noise-free tolerance.
        assert!((b.x - m.x).hypot(b.y - m.y) < 0.05, "{m:?} {b:?}");
    }
}

/// Markers under uneven lighting (a dark-to-bright ramp plus a bright corner) with an adaptive
/// threshold: found, with no false blobs from the lighting.
#[test]
fn adaptive_threshold_follows_uneven_lighting() {
    let (w, h) = (320, 240);
    let mut rng = Pcg64::seed_from_u64(17);
    let bg = |x: usize, y: usize| 5.0 + 100.0 * x as f64 / w as f64 + 60.0 * (-((y as f64) / 60.0)).exp();
    let markers = random_markers(8, w, h, (60.0, 90.0), &mut rng);
    let frame = quantise(&render_f(w, h, bg, &markers), w, h, 1.5, &mut rng);
    let p = DetectParams {
        threshold: Threshold::Adaptive { window: 41, offset: 15 },
        min_area: 3,
        ..DetectParams::default()
    };
    let blobs = detect(&frame, &p, None, None).unwrap();
    let matched = match_blobs(&markers, &blobs);
    for (m, b) in markers.iter().zip(matched) {
        // The local mean under a 41-px window shifts by < 1 grey level across a marker (the ramp's
        // 0.3 levels/px is linear, so its effect is symmetric); the marker itself adds to the mean
        // equally on both sides. 0.1 px covers noise 1.5 on dim markers.
        assert!((b.x - m.x).hypot(b.y - m.y) < 0.1, "{m:?} {b:?}");
    }
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let img = GrayImage { width: 10, height: 10, data: vec![0; 99] };
    assert!(matches!(detect(&img, &DetectParams::default(), None, None), Err(DetectError::BadImage { .. })));
    let img = GrayImage::filled(10, 10, 0);
    let mask = Mask::empty(10, 9);
    let e = detect(&img, &DetectParams::default(), Some(&mask), None).unwrap_err();
    assert!(e.to_string().contains("mask is 10x9"), "{e}");
    let bg = Background::from_levels(9, 10, vec![0; 90]).unwrap();
    assert!(matches!(detect(&img, &DetectParams::default(), None, Some(&bg)), Err(DetectError::SizeMismatch { .. })));
    let p = DetectParams { min_area: 10, max_area: 5, ..DetectParams::default() };
    assert!(detect(&img, &p, None, None).unwrap_err().to_string().contains("min_area"));
    let p = DetectParams { threshold: Threshold::Adaptive { window: 0, offset: 5 }, ..DetectParams::default() };
    assert!(detect(&img, &p, None, None).is_err());
    assert!(Background::learn::<GrayImage>(&[], BackgroundMethod::Median).is_err());
    let other = GrayImage::filled(5, 5, 0);
    assert!(Mask::learn(&[&img, &other], &DetectParams::default(), 2).is_err());
    // Empty and all-bright images: no panic.
    let empty = GrayImage { width: 0, height: 0, data: vec![] };
    assert!(detect(&empty, &DetectParams::default(), None, None).unwrap().is_empty());
    let full = GrayImage::filled(50, 40, 255);
    let b = detect(&full, &DetectParams { max_area: u32::MAX, ..DetectParams::default() }, None, None).unwrap();
    assert_eq!(b.len(), 1);
    assert_eq!((b[0].x, b[0].y, b[0].area), (24.5, 19.5, 2000));
}

/// OpenCV's sample `detect_blob.png` (numbers in the shared data README), bright shapes on black.
///
/// OpenCV's `SimpleBlobDetector` thresholds at 50, 60, .., 210, takes the contours at each level and
/// merges centres closer than 10 px across levels (keeping those seen at two levels or more), each
/// keypoint the average of its levels' contour centroids. With one threshold the flat shapes land on
/// the same centres; shapes whose extent changes with the threshold (the red gradient bar, the ring,
/// whose hole is a contour of its own there) do not.
#[test]
fn opencv_detect_blob_sample() {
    let Some(dir) = crate::formats::require_reference_data() else { return };
    let bytes = std::fs::read(dir.join("calib/opencv_samples_data/detect_blob.png")).unwrap();
    let img = GrayImage::decode(&bytes).unwrap();
    // filterByArea only (minArea 25, maxArea 1e6): one threshold at OpenCV's lowest level, 50, no
    // splitting (these are shapes, not markers; the image frame would split, see below).
    let p = DetectParams {
        threshold: Threshold::Fixed(50),
        min_area: 25,
        max_area: 1_000_000,
        split_merged: false,
        ..DetectParams::default()
    };
    let blobs = detect(&img, &p, None, None).unwrap();
    for b in &blobs {
        println!("blob ({:.2}, {:.2}) area {} peak {} roundness {:.3}", b.x, b.y, b.area, b.peak, b.roundness);
    }
    // 17, as OpenCV 4.14 / 5.1 per the README. They are the 16 shapes of grey level above 50 (the dark
    // blue ellipse is grey 23 and shows at no level) plus the image's 1-pixel frame (white right column,
    // dimmer top row and left column), 2059 pixels. OpenCV 4.10 (opencv-python-headless 4.10.0.84, run
    // here) finds 16: its findContours treats the outermost pixel ring as background, so it never sees
    // the frame; that the README's 17th is this frame is our reading, not checked against 4.14.
    assert_eq!(blobs.len(), 17);
    let frame: Vec<&Blob> = blobs.iter().filter(|b| b.area == 2059).collect();
    assert_eq!(frame.len(), 1, "the image frame");
    // OpenCV 4.10's 16 keypoints with the same parameters (measured here): centres within 1.5 px of
    // ours (the multi-level average of the flat shapes moves by anti-aliased edges only), except the
    // ring (its hole counts as a blob at the first level; 4.2 px) and the gradient bar (5.6 px).
    let cv410 = [
        (181.33, 60.60, 1.5),
        (64.28, 68.16, 1.5),
        (453.36, 126.57, 1.5),
        (334.00, 138.00, 1.5),
        (132.25, 156.93, 1.5),
        (228.89, 215.05, 4.5),
        (62.39, 238.12, 1.5),
        (445.58, 238.28, 1.5),
        (270.10, 287.24, 1.5),
        (340.00, 400.57, 1.5),
        (307.70, 473.02, 6.0),
        (55.85, 519.65, 2.0),
        (416.81, 542.39, 1.5),
        (218.13, 571.09, 1.5),
        (75.57, 659.07, 1.5),
        (315.01, 701.15, 1.5),
    ];
    for (x, y, tol) in cv410 {
        let d = blobs.iter().map(|b| (b.x - x).hypot(b.y - y)).fold(f64::INFINITY, f64::min);
        assert!(d < tol, "OpenCV 4.10 keypoint ({x}, {y}): nearest blob {d:.2} px away");
    }
    // With splitting on, the frame (two bright stretches joined by a dim one) becomes two parts.
    let split = detect(&img, &DetectParams { split_merged: true, ..p.clone() }, None, None).unwrap();
    assert_eq!(split.len(), 18);

    // OpenCV's defaults with blobColor 255: areas 25 ..= 5000, inertia ratio >= 0.1 (roundness >= 0.316),
    // convexity >= 0.95 and blob colour at the centre; we have no convexity, so min_fill 0.8 stands in
    // for the last two (it rejects the ring, the hollow square and the frame: hollow shapes).
    let p = DetectParams { max_area: 5000, min_roundness: 0.1f64.sqrt(), min_fill: 0.8, ..p };
    let blobs = detect(&img, &p, None, None).unwrap();
    for b in &blobs {
        println!("default-like ({:.3}, {:.3}) area {} roundness {:.3}", b.x, b.y, b.area, b.roundness);
    }
    assert_eq!(blobs.len(), 6, "{blobs:?}");
    let readme = [
        (181.331, 60.609),
        (64.288, 68.161),
        (453.268, 126.641),
        (62.398, 238.113),
        (445.646, 238.230),
        (308.300, 469.359),
    ];
    for (i, (x, y)) in readme.into_iter().enumerate() {
        let b = blobs.iter().min_by(|a, b| (a.x - x).hypot(a.y - y).total_cmp(&(b.x - x).hypot(b.y - y))).unwrap();
        let d = (b.x - x).hypot(b.y - y);
        println!("README keypoint ({x}, {y}): ours ({:.3}, {:.3}), {d:.3} px", b.x, b.y);
        if i < 5 {
            // Flat shapes: the same centre up to anti-aliased edge pixels, ~0.1 px; 1 px per the brief.
            assert!(d < 1.0, "({x}, {y}) vs {b:?}");
        } else {
            // The red bar darkens downwards: OpenCV averages its binary centroids at levels 50 .. 90,
            // which shrink upwards; ours weighs each pixel by its value above 50 at the one level. Same
            // column, 9 px lower (measured 9.1); 10 px bounds it.
            assert!((b.x - x).abs() < 1.0 && (b.y - y).abs() < 10.0, "({x}, {y}) vs {b:?}");
        }
    }
}

/// Detection time for a 1280 x 1024 8-bit frame with 40 markers (printed, not asserted).
#[test]
fn speed_1280x1024_40_markers() {
    let mut rng = Pcg64::seed_from_u64(18);
    let (w, h) = (1280, 1024);
    let markers = random_markers(40, w, h, (120.0, 240.0), &mut rng);
    let img = quantise(&render_f(w, h, |_, _| 12.0, &markers), w, h, 2.0, &mut rng);
    let p = params(40);
    let blobs = detect(&img, &p, None, None).unwrap();
    assert_eq!(blobs.len(), 40);
    let n = 50;
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(detect(std::hint::black_box(&img), &p, None, None).unwrap());
    }
    let fixed = t0.elapsed().as_secs_f64() / f64::from(n) * 1e3;
    let bg = Background::from_levels(w, h, vec![10; w * h]).unwrap();
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(detect(&img, &p, None, Some(&bg)).unwrap());
    }
    let with_bg = t0.elapsed().as_secs_f64() / f64::from(n) * 1e3;
    let pa = DetectParams { threshold: Threshold::Adaptive { window: 31, offset: 25 }, ..p.clone() };
    let t0 = std::time::Instant::now();
    for _ in 0..n / 5 {
        std::hint::black_box(detect(&img, &pa, None, None).unwrap());
    }
    let adaptive = t0.elapsed().as_secs_f64() / f64::from(n / 5) * 1e3;
    println!("1280x1024, 40 markers: fixed {fixed:.3} ms, with background {with_bg:.3} ms, adaptive {adaptive:.3} ms");
}

/// The sliding box sums of the adaptive threshold against a brute-force mean, border windows included:
/// the same foreground pixels and the same thresholds.
#[test]
fn adaptive_threshold_matches_brute_force() {
    let mut rng = Pcg64::seed_from_u64(19);
    for (w, h, window, offset) in [(37usize, 23usize, 7usize, 3i32), (20, 41, 9, -2), (5, 4, 11, 0), (16, 16, 1, 0)] {
        let data: Vec<u8> = (0..w * h).map(|_| rng.gen_range(0..=255u8)).collect();
        let t = components::Thresholds::Adaptive { window, offset };
        let l = components::label(&data, w, h, &t);
        let mut got = vec![None; w * h];
        for c in 0..l.count() {
            for r in l.runs_of(c) {
                for x in r.x0..r.x1 {
                    got[r.y as usize * w + x as usize] = Some(l.threshold_at(r, x));
                }
            }
        }
        let rad = window / 2;
        for y in 0..h {
            for x in 0..w {
                let (mut s, mut n) = (0u64, 0u64);
                for yy in y.saturating_sub(rad)..(y + rad + 1).min(h) {
                    for xx in x.saturating_sub(rad)..(x + rad + 1).min(w) {
                        s += u64::from(data[yy * w + xx]);
                        n += 1;
                    }
                }
                let thr = ((s / n) as i64 + i64::from(offset)).max(0) as u32;
                let want = (u32::from(data[y * w + x]) > thr).then_some(thr);
                assert_eq!(got[y * w + x], want, "{w}x{h} window {window}: pixel ({x}, {y})");
            }
        }
    }
}
