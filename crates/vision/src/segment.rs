//! Frames → fluid masks, without downloaded weights: a background model (the
//! per-pixel median of the frames, or a clean plate), the colour difference to it, an Otsu
//! threshold, morphological opening and closing, and the largest connected components.

use image::{GrayImage, Luma, RgbImage};
use imageproc::contrast::otsu_level;
use imageproc::distance_transform::Norm;
use imageproc::morphology::{close, open};
use imageproc::region_labelling::{connected_components, Connectivity};

/// Segmentation settings.
#[derive(Clone, Debug)]
pub struct SegmentOptions {
    /// Radius of the opening (removes specks); 0 = none. The square is (2k+1)².
    pub open_radius: u8,
    /// Radius of the closing (fills gaps between particles); 3 = a 7×7 closing.
    pub close_radius: u8,
    /// The colour difference (0–255, RGB distance / √3) never counts as fluid below this,
    /// whatever Otsu says: a frame without fluid must come out empty.
    pub min_difference: u8,
    /// Components smaller than this fraction of the largest are dropped.
    pub min_component_fraction: f32,
    /// Components smaller than this many pixels are dropped.
    pub min_component_pixels: u32,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        Self {
            open_radius: 1,
            close_radius: 3,
            min_difference: 20,
            min_component_fraction: 0.05,
            min_component_pixels: 30,
        }
    }
}

/// The per-pixel, per-channel median of `frames` (all the same size): the background where
/// the fluid covers each pixel in fewer than half the frames.
pub fn median_background(frames: &[RgbImage]) -> RgbImage {
    assert!(!frames.is_empty());
    let (w, h) = frames[0].dimensions();
    let mut vals = Vec::with_capacity(frames.len());
    RgbImage::from_fn(w, h, |x, y| {
        let mut out = [0u8; 3];
        for (c, o) in out.iter_mut().enumerate() {
            vals.clear();
            vals.extend(frames.iter().map(|f| f.get_pixel(x, y).0[c]));
            vals.sort_unstable();
            *o = vals[vals.len() / 2];
        }
        image::Rgb(out)
    })
}

/// The colour difference to the background: RGB distance / √3, 0–255.
pub fn difference(frame: &RgbImage, background: &RgbImage) -> GrayImage {
    GrayImage::from_fn(frame.width(), frame.height(), |x, y| {
        let (a, b) = (frame.get_pixel(x, y).0, background.get_pixel(x, y).0);
        let d2: f32 = (0..3).map(|c| (a[c] as f32 - b[c] as f32).powi(2)).sum();
        Luma([(d2 / 3.0).sqrt().round().min(255.0) as u8])
    })
}

/// A segmented frame.
pub struct Segmentation {
    /// 255 = fluid.
    pub mask: GrayImage,
    /// The threshold used (Otsu's, raised to `min_difference`).
    pub threshold: u8,
    /// Connected components kept.
    pub components: usize,
}

/// Segments one frame against a background of the same size.
pub fn segment(frame: &RgbImage, background: &RgbImage, opts: &SegmentOptions) -> Segmentation {
    let diff = difference(frame, background);
    let threshold = otsu_level(&diff).max(opts.min_difference);
    let mut mask = GrayImage::from_fn(diff.width(), diff.height(), |x, y| {
        Luma([if diff.get_pixel(x, y).0[0] > threshold {
            255
        } else {
            0
        }])
    });
    if opts.open_radius > 0 {
        mask = open(&mask, Norm::LInf, opts.open_radius);
    }
    if opts.close_radius > 0 {
        mask = close(&mask, Norm::LInf, opts.close_radius);
    }
    let (mask, components) = keep_large_components(&mask, opts);
    Segmentation {
        mask,
        threshold,
        components,
    }
}

/// Keeps the connected components (8-connected) of at least `min_component_pixels` and
/// `min_component_fraction` of the largest.
fn keep_large_components(mask: &GrayImage, opts: &SegmentOptions) -> (GrayImage, usize) {
    let labels = connected_components(mask, Connectivity::Eight, Luma([0u8]));
    let mut area: Vec<u32> = Vec::new();
    for p in labels.pixels() {
        let l = p.0[0] as usize;
        if l > 0 {
            if area.len() < l {
                area.resize(l, 0);
            }
            area[l - 1] += 1;
        }
    }
    let largest = area.iter().copied().max().unwrap_or(0);
    let min = (opts.min_component_fraction * largest as f32)
        .ceil()
        .max(opts.min_component_pixels as f32) as u32;
    let keep: Vec<bool> = area.iter().map(|&a| a >= min).collect();
    let out = GrayImage::from_fn(mask.width(), mask.height(), |x, y| {
        let l = labels.get_pixel(x, y).0[0] as usize;
        Luma([if l > 0 && keep[l - 1] { 255 } else { 0 }])
    });
    (out, keep.iter().filter(|k| **k).count())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_disc_and_drops_specks() {
        let bg = RgbImage::from_pixel(60, 40, image::Rgb([120, 120, 120]));
        let mut f = bg.clone();
        for y in 0..40u32 {
            for x in 0..60u32 {
                let (dx, dy) = (x as f32 - 30.0, y as f32 - 20.0);
                if dx * dx + dy * dy < 100.0 {
                    f.put_pixel(x, y, image::Rgb([30, 90, 210]));
                }
            }
        }
        f.put_pixel(3, 3, image::Rgb([255, 0, 0]));
        let s = segment(&f, &bg, &SegmentOptions::default());
        assert_eq!(s.components, 1);
        assert_eq!(s.mask.get_pixel(30, 20).0[0], 255);
        assert_eq!(s.mask.get_pixel(3, 3).0[0], 0);
        let empty = segment(&bg, &bg, &SegmentOptions::default());
        assert!(empty.mask.pixels().all(|p| p.0[0] == 0));
    }

    #[test]
    fn median_ignores_a_passing_object() {
        let bg = RgbImage::from_pixel(4, 4, image::Rgb([10, 20, 30]));
        let mut a = bg.clone();
        a.put_pixel(1, 1, image::Rgb([200, 200, 200]));
        let m = median_background(&[a, bg.clone(), bg.clone()]);
        assert_eq!(m, bg);
    }
}
