//! CLIP's image preprocessing: resize the short side bicubically, centre-crop, normalize
//! with CLIP's mean and standard deviation.
//!
//! The resize reproduces Pillow's `Image.resize(..., BICUBIC)` (what both OpenAI's CLIP and
//! `transformers`' `CLIPImageProcessor` call) to the bit: the same filter (a = -0.5), the
//! same support widened by the downscaling factor (antialiasing), the same 22-bit
//! fixed-point coefficients and rounding, the horizontal pass first into an 8-bit image,
//! then the vertical pass. The `image` crate's CatmullRom filter computes in floating point
//! without the 8-bit intermediate and is off by a level here and there.

use std::path::Path;

use image::RgbImage;
use serde::Deserialize;
use tch::{Kind, Tensor};

use super::ClipError;

/// CLIP's per-channel mean (RGB), as in OpenAI's code and `preprocessor_config.json`.
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
/// CLIP's per-channel standard deviation (RGB).
// OpenAI's published digits, kept for recognisability; they round to the same f32.
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// How images are turned into pixel tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocess {
    /// The short side is resized to this many pixels.
    pub shortest_edge: u32,
    /// Centre crop, `(height, width)`.
    pub crop: (u32, u32),
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Preprocess {
    /// CLIP's preprocessing for a model whose input is `image_size` square.
    pub fn clip(image_size: u32) -> Self {
        Preprocess { shortest_edge: image_size, crop: (image_size, image_size), mean: CLIP_MEAN, std: CLIP_STD }
    }

    /// Reads a Hugging Face `preprocessor_config.json` (old and new spellings of `size` and
    /// `crop_size`); keys it lacks keep `self`'s values.
    pub fn with_hf_config(mut self, path: &Path) -> Result<Self, ClipError> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Size {
            Square(u32),
            Edge { shortest_edge: u32 },
            Hw { height: u32, width: u32 },
        }
        #[derive(Deserialize)]
        struct Hf {
            size: Option<Size>,
            crop_size: Option<Size>,
            image_mean: Option<[f32; 3]>,
            image_std: Option<[f32; 3]>,
            resample: Option<u32>,
            do_center_crop: Option<bool>,
        }
        let text = std::fs::read_to_string(path).map_err(|e| ClipError::Io { path: path.to_path_buf(), source: e })?;
        let hf: Hf = serde_json::from_str(&text)
            .map_err(|e| ClipError::Config(format!("{}: not a CLIP preprocessor config: {e}", path.display())))?;
        let unsupported = |what: String| {
            ClipError::Config(format!(
                "{}: {what} is not supported (CLIP uses bicubic resize + centre crop)",
                path.display()
            ))
        };
        if let Some(r) = hf.resample.filter(|&r| r != 3) {
            return Err(unsupported(format!("resample = {r}")));
        }
        if hf.do_center_crop == Some(false) {
            return Err(unsupported("do_center_crop = false".into()));
        }
        match hf.size {
            Some(Size::Square(s)) | Some(Size::Edge { shortest_edge: s }) => self.shortest_edge = s,
            Some(Size::Hw { .. }) => return Err(unsupported("resizing to a fixed height and width".into())),
            None => {}
        }
        match hf.crop_size {
            Some(Size::Square(s)) | Some(Size::Edge { shortest_edge: s }) => self.crop = (s, s),
            Some(Size::Hw { height, width }) => self.crop = (height, width),
            None => {}
        }
        self.mean = hf.image_mean.unwrap_or(self.mean);
        self.std = hf.image_std.unwrap_or(self.std);
        if self.shortest_edge == 0 || self.crop.0 == 0 || self.crop.1 == 0 || self.std.contains(&0.0) {
            return Err(ClipError::Config(format!("{}: sizes and std must be non-zero", path.display())));
        }
        Ok(self)
    }

    /// Resize + centre crop, as 8-bit RGB (what the model sees before normalization).
    pub fn resize_and_crop(&self, img: &RgbImage) -> Result<RgbImage, ClipError> {
        let (w, h) = img.dimensions();
        if w == 0 || h == 0 {
            return Err(ClipError::EmptyImage { width: w, height: h });
        }
        let (nw, nh) = short_side_size(w, h, self.shortest_edge);
        let resized = if (nw, nh) == (w, h) { img.clone() } else { resize_bicubic(img, nw, nh) };
        Ok(center_crop(&resized, self.crop.1, self.crop.0))
    }

    /// Normalized pixels `[3, H, W]` f32 of an already resized and cropped image.
    pub fn normalize(&self, img: &RgbImage) -> Tensor {
        let (w, h) = img.dimensions();
        let n = (w * h) as usize;
        let mut out = vec![0f32; 3 * n];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                // Same arithmetic as transformers: u8 * (1/255) then (x - mean) / std.
                let x = f32::from(p.0[c]) * (1.0 / 255.0);
                out[c * n + i] = (x - self.mean[c]) / self.std[c];
            }
        }
        Tensor::from_slice(&out).view([3, i64::from(h), i64::from(w)])
    }

    /// The full path: `[3, crop_h, crop_w]` f32.
    pub fn pixels(&self, img: &RgbImage) -> Result<Tensor, ClipError> {
        Ok(self.normalize(&self.resize_and_crop(img)?))
    }

    /// A batch `[B, 3, crop_h, crop_w]`.
    pub fn batch(&self, imgs: &[&RgbImage]) -> Result<Tensor, ClipError> {
        let ts = imgs.iter().map(|i| self.pixels(i)).collect::<Result<Vec<_>, _>>()?;
        Ok(Tensor::stack(&ts, 0).to_kind(Kind::Float))
    }
}

/// `(width, height)` after resizing the short side to `edge`, the long side scaled and
/// truncated as `transformers`' `get_resize_output_image_size` (and torchvision) do.
pub fn short_side_size(w: u32, h: u32, edge: u32) -> (u32, u32) {
    let (short, long) = if w <= h { (w, h) } else { (h, w) };
    let new_long = (f64::from(edge) * f64::from(long) / f64::from(short)) as u32;
    if w <= h {
        (edge, new_long)
    } else {
        (new_long, edge)
    }
}

/// Centre crop to `cw x ch` with `transformers`' offsets (`(size - crop) // 2`); an image
/// smaller than the crop is padded with zeros around the centre, as there.
pub fn center_crop(img: &RgbImage, cw: u32, ch: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    if w >= cw && h >= ch {
        return image::imageops::crop_imm(img, (w - cw) / 2, (h - ch) / 2, cw, ch).to_image();
    }
    let mut out = RgbImage::new(cw, ch);
    let left = (i64::from(cw) - i64::from(w)).div_euclid(2);
    let top = (i64::from(ch) - i64::from(h)).div_euclid(2);
    for (x, y, p) in out.enumerate_pixels_mut() {
        let (sx, sy) = (i64::from(x) - left, i64::from(y) - top);
        if (0..i64::from(w)).contains(&sx) && (0..i64::from(h)).contains(&sy) {
            *p = *img.get_pixel(sx as u32, sy as u32);
        }
    }
    out
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: per output pixel, the first
/// input pixel, the count, and fixed-point weights (`ksize` per output pixel).
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    k: Vec<i32>,
}

fn coeffs(in_size: u32, out_size: u32) -> Coeffs {
    let scale = f64::from(in_size) / f64::from(out_size);
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size as usize);
    let mut k = vec![0i32; out_size as usize * ksize];
    let mut w = vec![0f64; ksize];
    for xx in 0..out_size as usize {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) truncates toward zero, as `as i64` does.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(i64::from(in_size)) as usize - xmin;
        let mut ww = 0.0;
        for (x, wx) in w.iter_mut().enumerate().take(xmax) {
            *wx = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            ww += *wx;
        }
        for x in 0..ksize {
            let v = if x < xmax && ww != 0.0 {
                w[x] / ww
            } else if x < xmax {
                w[x]
            } else {
                0.0
            };
            let f = v * f64::from(1u32 << PRECISION_BITS);
            k[xx * ksize + x] = if v < 0.0 { (-0.5 + f) as i32 } else { (0.5 + f) as i32 };
        }
        bounds.push((xmin, xmax));
    }
    Coeffs { ksize, bounds, k }
}

fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes like Pillow's `Image.resize((w, h), Image.BICUBIC)` on an RGB image.
pub fn resize_bicubic(img: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
    let (in_w, in_h) = img.dimensions();
    let src = img.as_raw();
    let horiz = coeffs(in_w, out_w);
    let vert = coeffs(in_h, out_h);
    let need_h = out_w != in_w;
    let need_v = out_h != in_h;

    // Horizontal pass over only the rows the vertical pass will read.
    let (first_row, tmp, tmp_w) = if need_h {
        let first = vert.bounds[0].0;
        let last = vert.bounds.last().map(|&(a, n)| a + n).unwrap_or(in_h as usize);
        let rows = if need_v { first..last } else { 0..in_h as usize };
        let first = rows.start;
        let mut tmp = vec![0u8; rows.len() * out_w as usize * 3];
        let row_len = in_w as usize * 3;
        for (r, y) in rows.enumerate() {
            let line = &src[y * row_len..(y + 1) * row_len];
            let out = &mut tmp[r * out_w as usize * 3..(r + 1) * out_w as usize * 3];
            for (xx, &(xmin, n)) in horiz.bounds.iter().enumerate() {
                let k = &horiz.k[xx * horiz.ksize..xx * horiz.ksize + n];
                let mut ss = [1i32 << (PRECISION_BITS - 1); 3];
                for (x, &kx) in k.iter().enumerate() {
                    let p = &line[(xmin + x) * 3..(xmin + x) * 3 + 3];
                    for c in 0..3 {
                        ss[c] += i32::from(p[c]) * kx;
                    }
                }
                for c in 0..3 {
                    out[xx * 3 + c] = clip8(ss[c]);
                }
            }
        }
        (first, tmp, out_w)
    } else {
        (0, src.to_vec(), in_w)
    };
    if !need_v {
        return RgbImage::from_raw(tmp_w, in_h, tmp).expect("buffer size matches");
    }

    let row_len = tmp_w as usize * 3;
    let mut out = vec![0u8; out_h as usize * row_len];
    for (yy, &(ymin, n)) in vert.bounds.iter().enumerate() {
        let k = &vert.k[yy * vert.ksize..yy * vert.ksize + n];
        let ymin = ymin - first_row;
        let orow = &mut out[yy * row_len..(yy + 1) * row_len];
        for (i, o) in orow.iter_mut().enumerate() {
            let mut ss = 1i32 << (PRECISION_BITS - 1);
            for (y, &ky) in k.iter().enumerate() {
                ss += i32::from(tmp[(ymin + y) * row_len + i]) * ky;
            }
            *o = clip8(ss);
        }
    }
    RgbImage::from_raw(tmp_w, out_h, out).expect("buffer size matches")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_side_goes_to_the_edge_and_the_long_side_truncates() {
        assert_eq!(short_side_size(640, 480, 224), (298, 224));
        assert_eq!(short_side_size(173, 229, 224), (224, 296));
        assert_eq!(short_side_size(160, 107, 224), (334, 224));
        assert_eq!(short_side_size(224, 224, 224), (224, 224));
    }

    #[test]
    fn weights_of_each_output_pixel_sum_to_one_in_fixed_point() {
        for (i, o) in [(640, 298), (107, 224), (229, 296), (5, 3)] {
            let c = coeffs(i, o);
            for (xx, &(_, n)) in c.bounds.iter().enumerate() {
                let s: i64 = c.k[xx * c.ksize..xx * c.ksize + n].iter().map(|&k| i64::from(k)).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= n as i64, "{i}->{o} pixel {xx}: {s}");
            }
        }
    }

    #[test]
    fn a_flat_image_stays_flat_and_crop_is_centred() {
        let img = RgbImage::from_pixel(97, 60, image::Rgb([10, 128, 250]));
        let out = Preprocess::clip(224).resize_and_crop(&img).unwrap();
        assert_eq!(out.dimensions(), (224, 224));
        assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
        let mut img = RgbImage::new(5, 3);
        img.put_pixel(2, 1, image::Rgb([1, 2, 3]));
        assert_eq!(center_crop(&img, 1, 1).get_pixel(0, 0).0, [1, 2, 3]);
    }

    #[test]
    fn empty_images_are_refused() {
        let e = Preprocess::clip(224).pixels(&RgbImage::new(0, 10)).unwrap_err();
        assert!(e.to_string().contains("0x10"), "{e}");
    }
}
