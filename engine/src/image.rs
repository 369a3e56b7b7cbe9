//! Greyscale images decoded from PNG, JPEG or PGM bytes: 8-bit [`GrayImage`] (checkerboard calibration) and
//! [`GrayImage16`] at the file's own depth (blob detection).
//!
//! Convention (as the camera model): pixel `(x, y)` is `data[y * width + x]`, and integer coordinates are
//! pixel *centres*, so the image spans `[-0.5, width - 0.5] x [-0.5, height - 0.5]`.

/// A row-major 8-bit greyscale image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `width * height` luma values, row by row.
    pub data: Vec<u8>,
}

/// Why bytes could not be decoded into a [`GrayImage`].
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The bytes start with no known image signature.
    #[error("not an image (first bytes {first_bytes}); expected a PNG, JPEG or PGM file")]
    NotAnImage {
        /// The first (up to 8) bytes in hex.
        first_bytes: String,
    },
    /// The signature is known but the file is damaged, truncated or uses an unsupported variant.
    #[error("{format} image could not be decoded: {detail}; re-save it as an 8-bit PNG or JPEG")]
    Decode {
        /// The format the signature announced.
        format: String,
        /// What the decoder said.
        detail: String,
    },
    /// The image has no pixels.
    #[error("image is empty ({width}x{height} pixels)")]
    Empty {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
    },
}

/// Decode PNG, JPEG or PNM bytes into the `image` crate's picture and its size; errors for bytes that
/// are no image, other formats and empty pictures.
fn decode_any(bytes: &[u8]) -> Result<(image::DynamicImage, usize, usize), ImageError> {
    let format = image::guess_format(bytes).map_err(|_| ImageError::NotAnImage { first_bytes: hex_head(bytes) })?;
    let supported = matches!(format, image::ImageFormat::Png | image::ImageFormat::Jpeg | image::ImageFormat::Pnm);
    let name = format!("{format:?}").to_uppercase();
    if !supported {
        return Err(ImageError::Decode { format: name, detail: "format not supported".into() });
    }
    let img = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| ImageError::Decode { format: name.clone(), detail: e.to_string() })?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    if width == 0 || height == 0 {
        return Err(ImageError::Empty { width, height });
    }
    Ok((img, width, height))
}

impl GrayImage {
    /// A `width x height` image filled with `value`.
    pub fn filled(width: usize, height: usize, value: u8) -> Self {
        GrayImage { width, height, data: vec![value; width * height] }
    }

    /// Decode PNG, JPEG or PGM (8- or 16-bit) bytes. Colour is converted to luma with OpenCV's weights
    /// (0.299 R + 0.587 G + 0.114 B); 16-bit samples are scaled to 8 bits (`v * 255 / 65535`, rounded).
    pub fn decode(bytes: &[u8]) -> Result<GrayImage, ImageError> {
        let (img, width, height) = decode_any(bytes)?;
        let data = luma8_of(img);
        Ok(GrayImage { width, height, data })
    }

    /// The pixel at integer coordinates, `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<u8> {
        if x < self.width && y < self.height {
            self.data.get(y * self.width + x).copied()
        } else {
            None
        }
    }
}

/// A row-major greyscale image at the file's own bit depth (8 or 16 bits), for blob detection where
/// 16-bit sensors keep their full range. Same pixel convention as [`GrayImage`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage16 {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Bits per sample of the source: 8 (values 0..=255) or 16 (values 0..=65535).
    pub bit_depth: u8,
    /// `width * height` luma values, row by row, unscaled.
    pub data: Vec<u16>,
}

impl GrayImage16 {
    /// Decode PNG, JPEG or PGM bytes without losing depth: 16-bit files keep their 16-bit values,
    /// 8-bit files give values 0..=255 (`bit_depth` 8). Colour becomes luma with OpenCV's weights.
    pub fn decode(bytes: &[u8]) -> Result<GrayImage16, ImageError> {
        let (img, width, height) = decode_any(bytes)?;
        let sixteen = matches!(
            img,
            image::DynamicImage::ImageLuma16(_)
                | image::DynamicImage::ImageLumaA16(_)
                | image::DynamicImage::ImageRgb16(_)
                | image::DynamicImage::ImageRgba16(_)
        );
        if !sixteen {
            let data = luma8_of(img).into_iter().map(u16::from).collect();
            return Ok(GrayImage16 { width, height, bit_depth: 8, data });
        }
        let data = match img {
            image::DynamicImage::ImageLuma16(g) => g.into_raw(),
            image::DynamicImage::ImageLumaA16(g) => g.into_raw().chunks_exact(2).map(|c| c[0]).collect(),
            other => other
                .to_rgb16()
                .into_raw()
                .chunks_exact(3)
                .map(|c| {
                    let l = 0.299 * f64::from(c[0]) + 0.587 * f64::from(c[1]) + 0.114 * f64::from(c[2]);
                    l.round().clamp(0.0, 65535.0) as u16
                })
                .collect(),
        };
        Ok(GrayImage16 { width, height, bit_depth: 16, data })
    }

    /// The pixel at integer coordinates, `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<u16> {
        if x < self.width && y < self.height {
            self.data.get(y * self.width + x).copied()
        } else {
            None
        }
    }
}

/// 8-bit luma of a decoded image (OpenCV weights; 16-bit scaled to 8 bits).
fn luma8_of(img: image::DynamicImage) -> Vec<u8> {
    match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw(),
        image::DynamicImage::ImageLuma16(g) => g.into_raw().into_iter().map(scale16).collect(),
        image::DynamicImage::ImageLumaA16(g) => g.into_raw().chunks_exact(2).map(|c| scale16(c[0])).collect(),
        image::DynamicImage::ImageRgb16(_) | image::DynamicImage::ImageRgba16(_) => {
            let rgb = img.to_rgb16();
            rgb.into_raw()
                .chunks_exact(3)
                .map(|c| luma(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]), 255.0 / 65535.0))
                .collect()
        }
        other => {
            let rgb = other.to_rgb8();
            rgb.into_raw()
                .chunks_exact(3)
                .map(|c| luma(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]), 1.0))
                .collect()
        }
    }
}

fn scale16(v: u16) -> u8 {
    ((u32::from(v) * 255 + 32767) / 65535) as u8
}

fn luma(r: f64, g: f64, b: f64, scale: f64) -> u8 {
    (scale * (0.299 * r + 0.587 * g + 0.114 * b)).round().clamp(0.0, 255.0) as u8
}

fn hex_head(bytes: &[u8]) -> String {
    if bytes.is_empty() {
        return "none: the input is empty".into();
    }
    bytes.iter().take(8).map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_is_not_an_image() {
        for bytes in [&b""[..], b"hello world, not an image", &[0u8, 1, 2, 3, 4, 5, 6, 7, 8, 9]] {
            let e = GrayImage::decode(bytes).unwrap_err();
            assert!(e.to_string().starts_with("not an image (first bytes"), "{e}");
        }
    }

    /// A PNG signature followed by junk: a decode error naming PNG, no panic.
    #[test]
    fn truncated_png_is_a_decode_error() {
        let mut bytes = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
        bytes.extend_from_slice(&[0u8; 40]);
        let e = GrayImage::decode(&bytes).unwrap_err();
        assert!(matches!(e, ImageError::Decode { .. }), "{e}");
        assert!(e.to_string().contains("PNG"), "{e}");
    }

    /// Hand-written PGM files: 8-bit exact, 16-bit scaled to 8 bits.
    #[test]
    fn pgm_8_and_16_bit() {
        let mut p8 = b"P5\n3 2\n255\n".to_vec();
        p8.extend_from_slice(&[0, 10, 20, 30, 40, 255]);
        let g = GrayImage::decode(&p8).unwrap();
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!(g.data, vec![0, 10, 20, 30, 40, 255]);
        assert_eq!(g.get(2, 1), Some(255));
        assert_eq!(g.get(3, 0), None);

        let mut p16 = b"P5\n2 1\n65535\n".to_vec();
        p16.extend_from_slice(&[0xff, 0xff, 0x80, 0x00]); // big-endian 65535, 32768
        let g = GrayImage::decode(&p16).unwrap();
        assert_eq!(g.data, vec![255, 128]);
    }

    /// 16-bit PGM keeps its values in `GrayImage16`; 8-bit files widen unchanged.
    #[test]
    fn pgm_16_bit_full_depth() {
        let mut p16 = b"P5\n2 1\n65535\n".to_vec();
        p16.extend_from_slice(&[0xff, 0xff, 0x80, 0x01]);
        let g = GrayImage16::decode(&p16).unwrap();
        assert_eq!((g.width, g.height, g.bit_depth), (2, 1, 16));
        assert_eq!(g.data, vec![65535, 0x8001]);
        let mut p8 = b"P5\n3 1\n255\n".to_vec();
        p8.extend_from_slice(&[0, 10, 255]);
        let g = GrayImage16::decode(&p8).unwrap();
        assert_eq!((g.bit_depth, g.data.clone()), (8, vec![0, 10, 255]));
        assert_eq!(g.get(2, 0), Some(255));
        assert!(GrayImage16::decode(b"junk").is_err());
    }

    /// The real OpenCV sample JPEG decodes as 640x480 greyscale.
    #[test]
    fn opencv_sample_jpeg() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let bytes = std::fs::read(dir.join("calib/opencv_samples_data/left01.jpg")).unwrap();
        let g = GrayImage::decode(&bytes).unwrap();
        assert_eq!((g.width, g.height), (640, 480));
        assert_eq!(g.data.len(), 640 * 480);
        let png = std::fs::read(dir.join("calib/opencv_samples_data/detect_blob.png")).unwrap();
        let b = GrayImage::decode(&png).unwrap();
        assert_eq!((b.width, b.height), (541, 760));
    }
}
