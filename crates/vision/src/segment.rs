//! Frames → fluid masks, without downloaded weights: a background model (the
//! per-pixel median of the frames, or a clean plate), a per-pixel difference to it, an Otsu
//! threshold, morphological opening and closing, and the largest connected components.
//!
//! Three [`SegmentMethod`]s give the difference:
//! * [`SegmentMethod::Colour`]: the colour difference alone. Right for opaque liquid; clear
//!   water, which shows the background through it, comes out full of holes.
//! * [`SegmentMethod::Structure`]: also the change of local structure. Refraction distorts
//!   the background seen through the liquid, which lowers the local normalised
//!   cross-correlation with the plate where the plate is textured, and adds edges and
//!   highlights where it is flat. Shadows (darker, same chromaticity, same structure) are
//!   not fluid. The mask's enclosed holes are filled, and each cluster of fragments by its
//!   convex hull: a transparent body is often seen only by its outline.
//! * [`SegmentMethod::Learned`]: the probability of liquid from a [`LiquidProbability`]
//!   model trained on path-traced footage: by default the mean of
//!   [`crate::segment_unet::SegmentUNet`], a small convolutional network over the frame and
//!   the plate, and [`crate::segment_net::SegmentNet`], a per-pixel network over the same
//!   kind of cues as `Structure` at several scales ([`SegmentEnsemble`]); pixels above ½
//!   are liquid, the mask's holes are filled.

use std::str::FromStr;
use std::sync::Arc;

use image::{GrayImage, Luma, RgbImage};
use imageproc::contrast::otsu_level;
use imageproc::distance_transform::Norm;
use imageproc::drawing::draw_polygon_mut;
use imageproc::geometry::convex_hull;
use imageproc::morphology::{close, dilate, open};
use imageproc::point::Point;
use imageproc::region_labelling::{connected_components, Connectivity};
use rayon::prelude::*;

use crate::segment_net::SegmentNet;
use crate::segment_unet::SegmentUNet;

/// A learned model of where a frame shows liquid, given the clean plate: what
/// [`SegmentMethod::Learned`] thresholds. [`SegmentUNet`] and [`SegmentNet`] implement it,
/// and [`SegmentEnsemble`] averages several (the shipped segmenter averages those two);
/// another model plugs in through [`SegmentOptions::learned`].
pub trait LiquidProbability: Send + Sync + std::fmt::Debug {
    /// The probability that each pixel of `frame` shows liquid, 0–255; `plate` has the
    /// frame's size.
    fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage;
}

impl LiquidProbability for SegmentNet {
    fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage {
        SegmentNet::probability_map(self, frame, plate)
    }
}

impl LiquidProbability for SegmentUNet {
    fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage {
        SegmentUNet::probability_map(self, frame, plate)
    }
}

/// Several models' probabilities, averaged. The convolutional and the per-pixel networks
/// err in different places (the first misses faint spray, the second makes blocky
/// outlines), so their mean is better than either: on five tune clips left out of both
/// trainings, mask IoU 0.821 against 0.798 and 0.646 with sixteen training clips, 0.714
/// against 0.662 and 0.613 with five (bench/pathtraced/results.md).
#[derive(Clone, Debug)]
pub struct SegmentEnsemble {
    pub members: Vec<Arc<dyn LiquidProbability>>,
}

impl LiquidProbability for SegmentEnsemble {
    fn probability_map(&self, frame: &RgbImage, plate: &RgbImage) -> GrayImage {
        let maps: Vec<GrayImage> = self
            .members
            .iter()
            .map(|m| m.probability_map(frame, plate))
            .collect();
        let n = maps.len().max(1) as u32;
        let mut out = GrayImage::new(frame.width(), frame.height());
        for (i, q) in out.as_mut().iter_mut().enumerate() {
            let sum: u32 = maps.iter().map(|m| m.as_raw()[i] as u32).sum();
            *q = ((sum + n / 2) / n) as u8;
        }
        out
    }
}

impl SegmentEnsemble {
    /// The segmenter shipped in the binary: the mean of [`SegmentUNet::shipped`] and
    /// [`SegmentNet::shipped`].
    pub fn shipped() -> &'static SegmentEnsemble {
        static SHIPPED: std::sync::OnceLock<SegmentEnsemble> = std::sync::OnceLock::new();
        SHIPPED.get_or_init(|| SegmentEnsemble {
            members: vec![
                Arc::new(SegmentUNet::shipped().clone()),
                Arc::new(SegmentNet::shipped().clone()),
            ],
        })
    }
}

/// Reads a segmentation model file written by `train-segment`, of either network (told
/// apart by the file's `format` metadata); errors name the file.
pub fn load_segmenter(
    path: &std::path::Path,
) -> Result<Arc<dyn LiquidProbability>, crate::VisionError> {
    use crate::{segment_net, segment_unet};
    let bytes = std::fs::read(path).map_err(|e| crate::VisionError::io(path, e))?;
    match crate::mlp::model_format(&bytes) {
        Some(f) if f == segment_net::MODEL_FORMAT => {
            Ok(Arc::new(SegmentNet::from_bytes(&bytes, path)?))
        }
        Some(f) if f != segment_unet::MODEL_FORMAT => Err(crate::VisionError::invalid(
            path,
            format!(
                "a `{f}` model, not a segmentation model ({} or {})",
                segment_unet::MODEL_FORMAT,
                segment_net::MODEL_FORMAT
            ),
        )),
        // Without a format, the convolutional network's reader says what is wrong.
        _ => Ok(Arc::new(SegmentUNet::from_bytes(&bytes, path)?)),
    }
}

/// What makes a pixel differ from the background (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SegmentMethod {
    #[default]
    Colour,
    Structure,
    Learned,
}

impl FromStr for SegmentMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "colour" | "color" => Ok(Self::Colour),
            "structure" => Ok(Self::Structure),
            "learned" => Ok(Self::Learned),
            _ => Err(format!(
                "unknown segmentation method `{s}` (expected colour, structure or learned)"
            )),
        }
    }
}

/// Segmentation settings.
#[derive(Clone, Debug)]
pub struct SegmentOptions {
    pub method: SegmentMethod,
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
    /// [`SegmentMethod::Learned`]'s model; `None` is the one shipped in the binary
    /// ([`SegmentEnsemble::shipped`]).
    pub learned: Option<Arc<dyn LiquidProbability>>,
}

impl SegmentOptions {
    /// The settings for `method`: [`SegmentMethod::Structure`] closes over 11×11, since a
    /// transparent body's outline comes in fragments, and counts differences from 14 of 255
    /// (its faint edges are the evidence); [`SegmentMethod::Learned`] does not open (an
    /// opening erases spray droplets, which the networks see), closes over 3×3 (its masks
    /// have few gaps) and does not use `min_difference`.
    pub fn for_method(method: SegmentMethod) -> Self {
        let (open_radius, close_radius, min_difference) = match method {
            SegmentMethod::Colour => (1, 3, 20),
            SegmentMethod::Structure => (1, 5, 14),
            SegmentMethod::Learned => (0, 1, 20),
        };
        Self {
            method,
            open_radius,
            close_radius,
            min_difference,
            ..Self::default()
        }
    }
}

impl SegmentOptions {
    /// [`SegmentOptions::for_method`] with the learned segmenter named by `model`: `default`
    /// (the one shipped in the binary, unless a file of that name exists), a file written
    /// by `train-segment`, or several of these separated by commas, whose probabilities
    /// are averaged ([`SegmentEnsemble`]; `default,FILE` averages the shipped segmenter, as
    /// one member, with FILE). A model file with another method is refused, naming the
    /// file: it would be ignored.
    pub fn for_method_with_model(
        method: SegmentMethod,
        model: &str,
    ) -> Result<SegmentOptions, crate::VisionError> {
        let mut opts = Self::for_method(method);
        let path = std::path::Path::new(model);
        if model == "default" && !path.exists() {
            return Ok(opts);
        }
        if method != SegmentMethod::Learned {
            return Err(crate::VisionError::invalid(
                path,
                "a learned segmenter's model: it needs the `learned` segmentation method (--segment learned)",
            ));
        }
        let members = model
            .split(',')
            .map(|m| {
                let path = std::path::Path::new(m);
                if m == "default" && !path.exists() {
                    let shipped: Arc<dyn LiquidProbability> =
                        Arc::new(SegmentEnsemble::shipped().clone());
                    Ok(shipped)
                } else {
                    load_segmenter(path)
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        opts.learned = Some(if members.len() == 1 {
            members.into_iter().next().expect("one member")
        } else {
            Arc::new(SegmentEnsemble { members })
        });
        Ok(opts)
    }
}

impl Default for SegmentOptions {
    fn default() -> Self {
        Self {
            method: SegmentMethod::Colour,
            open_radius: 1,
            close_radius: 3,
            min_difference: 20,
            min_component_fraction: 0.05,
            min_component_pixels: 30,
            learned: None,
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
    /// The threshold used (Otsu's, raised to `min_difference`; 127, a probability of ½,
    /// for the learned segmenter).
    pub threshold: u8,
    /// Connected components kept.
    pub components: usize,
}

/// Half-width of the window of [`structure_difference`]'s local statistics (7×7).
const STRUCTURE_WINDOW: usize = 3;
/// The plate's local standard deviation (grey levels) from which it counts as fully
/// textured, so that a drop of the correlation means distortion rather than noise. Chosen on
/// the tune split of `bench/pathtraced` with the threshold floor below (6 → 1.5 and 20 → 14
/// raised its mean mask IoU 0.55 → 0.72; `bench/pathtraced/results.md`).
const TEXTURED_STD: f32 = 1.5;
/// Weight of the correlation drop (1 − NCC ∈ [0, 2]) on a textured plate, grey levels.
const CORRELATION_WEIGHT: f32 = 60.0;
/// New local contrast on a flat plate (edges, highlights) counts above this many grey
/// levels of standard deviation, with this weight.
const NEW_CONTRAST_FLOOR: f32 = 2.0;
const NEW_CONTRAST_WEIGHT: f32 = 4.0;
/// A shadow: every channel darker than this ratio of the plate, the channels' ratios within
/// this spread of each other (the chromaticity kept), and the structure kept (correlation
/// above this) where the plate is textured.
const SHADOW_RATIO: f32 = 0.97;
const SHADOW_CHROMA_SPREAD: f32 = 0.1;
const SHADOW_MIN_CORRELATION: f32 = 0.3;
/// Fragments closer than this (pixels, L∞) are one cluster for the convex-hull fill.
const HULL_GAP: u8 = 4;

/// Means over (2k+1)² windows (clamped at the borders) of several images at once, from
/// summed-area tables. By hand: imageproc's box filter takes 8-bit images and rounds, and
/// the correlation needs sums of products in floating point.
pub(crate) fn box_means(planes: &[Vec<f32>], w: usize, h: usize, k: usize) -> Vec<Vec<f32>> {
    planes
        .par_iter()
        .map(|p| {
            let mut sat = vec![0.0f64; (w + 1) * (h + 1)];
            for y in 0..h {
                let mut row = 0.0f64;
                for x in 0..w {
                    row += p[y * w + x] as f64;
                    sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
                }
            }
            let mut out = vec![0.0f32; w * h];
            for y in 0..h {
                let (y0, y1) = (y.saturating_sub(k), (y + k + 1).min(h));
                for x in 0..w {
                    let (x0, x1) = (x.saturating_sub(k), (x + k + 1).min(w));
                    let s =
                        sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                            + sat[y0 * (w + 1) + x0];
                    out[y * w + x] = (s / ((y1 - y0) * (x1 - x0)) as f64) as f32;
                }
            }
            out
        })
        .collect()
}

/// [`SegmentMethod::Structure`]'s difference, 0–255: the largest of the colour difference,
/// the weighted drop of the local correlation with the plate (where the plate is textured)
/// and the new local contrast (where it is flat); 0 where the change looks like a shadow.
pub fn structure_difference(frame: &RgbImage, background: &RgbImage) -> GrayImage {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let grey = |img: &RgbImage| -> Vec<f32> {
        img.pixels()
            .map(|p| (p.0[0] as f32 + p.0[1] as f32 + p.0[2] as f32) / 3.0)
            .collect()
    };
    let (f, b) = (grey(frame), grey(background));
    let prod = |a: &[f32], c: &[f32]| a.iter().zip(c).map(|(x, y)| x * y).collect::<Vec<_>>();
    let planes = [
        f.clone(),
        b.clone(),
        prod(&f, &f),
        prod(&b, &b),
        prod(&f, &b),
    ];
    let m = box_means(&planes, w, h, STRUCTURE_WINDOW);
    let colour = difference(frame, background);
    GrayImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        let var_f = (m[2][i] - m[0][i] * m[0][i]).max(0.0);
        let var_b = (m[3][i] - m[1][i] * m[1][i]).max(0.0);
        let ncc =
            ((m[4][i] - m[0][i] * m[1][i]) / (var_f * var_b).max(1e-6).sqrt()).clamp(-1.0, 1.0);
        let textured = (var_b.sqrt() / TEXTURED_STD).min(1.0);
        let (a, c) = (frame.get_pixel(x, y).0, background.get_pixel(x, y).0);
        let ratio: [f32; 3] = std::array::from_fn(|k| (a[k] as f32 + 4.0) / (c[k] as f32 + 4.0));
        let (lo, hi) = (
            ratio.iter().copied().fold(f32::INFINITY, f32::min),
            ratio.iter().copied().fold(0.0, f32::max),
        );
        let shadow = hi < SHADOW_RATIO
            && hi - lo < SHADOW_CHROMA_SPREAD
            && (ncc > SHADOW_MIN_CORRELATION || textured < 1.0);
        if shadow {
            return Luma([0]);
        }
        let decorrelated = (1.0 - ncc) * textured * CORRELATION_WEIGHT;
        let new_contrast = (var_f.sqrt() - var_b.sqrt() - NEW_CONTRAST_FLOOR).max(0.0)
            * NEW_CONTRAST_WEIGHT
            * (1.0 - textured);
        let d = (colour.get_pixel(x, y).0[0] as f32)
            .max(decorrelated)
            .max(new_contrast);
        Luma([d.round().min(255.0) as u8])
    })
}

/// Fills the holes of a mask: background regions (4-connected) that do not reach the image
/// border.
pub fn fill_holes(mask: &GrayImage) -> GrayImage {
    let inverse = GrayImage::from_fn(mask.width(), mask.height(), |x, y| {
        Luma([255 - mask.get_pixel(x, y).0[0]])
    });
    let (w, h) = mask.dimensions();
    if w < 3 || h < 3 {
        // Every pixel is on the border (and imageproc's labelling fails on such strips).
        return mask.clone();
    }
    let labels = connected_components(&inverse, Connectivity::Four, Luma([0u8]));
    let mut open_to_border = std::collections::HashSet::new();
    for x in 0..w {
        open_to_border.insert(labels.get_pixel(x, 0).0[0]);
        open_to_border.insert(labels.get_pixel(x, h - 1).0[0]);
    }
    for y in 0..h {
        open_to_border.insert(labels.get_pixel(0, y).0[0]);
        open_to_border.insert(labels.get_pixel(w - 1, y).0[0]);
    }
    GrayImage::from_fn(w, h, |x, y| {
        let l = labels.get_pixel(x, y).0[0];
        Luma([if l == 0 || !open_to_border.contains(&l) {
            255
        } else {
            0
        }])
    })
}

/// Fills the convex hull of each cluster of fragments (fragments within `gap` pixels of each
/// other, L∞, are one cluster).
pub fn fill_cluster_hulls(mask: &GrayImage, gap: u8) -> GrayImage {
    let clusters = connected_components(
        &dilate(mask, Norm::LInf, gap),
        Connectivity::Eight,
        Luma([0u8]),
    );
    let mut points: Vec<Vec<Point<i32>>> = Vec::new();
    for (x, y, p) in mask.enumerate_pixels() {
        if p.0[0] > 0 {
            let l = clusters.get_pixel(x, y).0[0] as usize;
            if points.len() < l {
                points.resize(l, Vec::new());
            }
            points[l - 1].push(Point::new(x as i32, y as i32));
        }
    }
    let mut out = mask.clone();
    for pts in points {
        let hull = convex_hull(pts);
        if hull.len() >= 3 {
            draw_polygon_mut(&mut out, &hull, Luma([255]));
        }
    }
    out
}

/// Segments one frame against a background of the same size.
pub fn segment(frame: &RgbImage, background: &RgbImage, opts: &SegmentOptions) -> Segmentation {
    let diff = match opts.method {
        SegmentMethod::Colour => difference(frame, background),
        SegmentMethod::Structure => structure_difference(frame, background),
        SegmentMethod::Learned => match opts.learned.as_deref() {
            Some(model) => model.probability_map(frame, background),
            None => SegmentEnsemble::shipped().probability_map(frame, background),
        },
    };
    segment_map(&diff, opts)
}

/// The mask of [`segment`] from its per-pixel map: the difference of `opts.method`, or the
/// learned probability, already computed (thresholded, cleaned up, small components dropped).
pub fn segment_map(diff: &GrayImage, opts: &SegmentOptions) -> Segmentation {
    let threshold = match opts.method {
        SegmentMethod::Learned => 127,
        _ => otsu_level(diff).max(opts.min_difference),
    };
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
    match opts.method {
        SegmentMethod::Structure => mask = fill_cluster_hulls(&fill_holes(&mask), HULL_GAP),
        SegmentMethod::Learned => mask = fill_holes(&mask),
        SegmentMethod::Colour => {}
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

    /// `default` may be a member of a comma-separated list: `default,default` averages the
    /// shipped segmenter with itself, which is the shipped segmenter; a missing file beside
    /// it is named.
    #[test]
    fn default_is_a_member_of_an_ensemble() {
        let opts = SegmentOptions::for_method_with_model(SegmentMethod::Learned, "default,default")
            .unwrap();
        let plate = RgbImage::from_pixel(40, 32, image::Rgb([120, 120, 120]));
        let mut frame = plate.clone();
        for y in 8..24 {
            for x in 10..30 {
                frame.put_pixel(x, y, image::Rgb([90, 130, 170]));
            }
        }
        let ensemble = opts.learned.expect("an ensemble");
        assert_eq!(
            ensemble.probability_map(&frame, &plate),
            SegmentEnsemble::shipped().probability_map(&frame, &plate)
        );
        let e = SegmentOptions::for_method_with_model(
            SegmentMethod::Learned,
            "default,/nonexistent/seg.safetensors",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("/nonexistent/seg.safetensors"), "{e}");
    }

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

    /// A hole is a background pixel with no 4-connected background path to the border:
    /// the obvious breadth-first reference for [`fill_holes`].
    fn holes_by_flood(mask: &GrayImage) -> GrayImage {
        let (w, h) = mask.dimensions();
        let mut reached = vec![false; (w * h) as usize];
        let mut queue = std::collections::VecDeque::new();
        for y in 0..h {
            for x in 0..w {
                let border = x == 0 || y == 0 || x == w - 1 || y == h - 1;
                if border && mask.get_pixel(x, y).0[0] == 0 {
                    reached[(y * w + x) as usize] = true;
                    queue.push_back((x, y));
                }
            }
        }
        while let Some((x, y)) = queue.pop_front() {
            let n = [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ];
            for (a, b) in n {
                if a < w
                    && b < h
                    && mask.get_pixel(a, b).0[0] == 0
                    && !reached[(b * w + a) as usize]
                {
                    reached[(b * w + a) as usize] = true;
                    queue.push_back((a, b));
                }
            }
        }
        GrayImage::from_fn(w, h, |x, y| {
            Luma([if reached[(y * w + x) as usize] {
                0
            } else {
                255
            }])
        })
    }

    #[test]
    fn fill_holes_matches_a_flood_fill_on_random_masks() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let (w, h) = (rng.random_range(1..24), rng.random_range(1..24));
            let p = rng.random_range(0.2..0.7);
            let m = GrayImage::from_fn(w, h, |_, _| {
                Luma([if rng.random_bool(p) { 255 } else { 0 }])
            });
            assert_eq!(fill_holes(&m), holes_by_flood(&m));
        }
        // A ring is filled; a ring open to the border is not.
        let ring = |open: bool| {
            GrayImage::from_fn(20, 20, |x, y| {
                let on = (4..=15).contains(&x)
                    && (4..=15).contains(&y)
                    && !((6..=13).contains(&x) && (6..=13).contains(&y));
                let gap = open && x >= 14 && (9..=10).contains(&y);
                Luma([if on && !gap { 255 } else { 0 }])
            })
        };
        assert_eq!(fill_holes(&ring(false)).get_pixel(10, 10).0[0], 255);
        assert_eq!(fill_holes(&ring(true)).get_pixel(10, 10).0[0], 0);
    }

    #[test]
    fn hulls_close_an_outline_in_fragments_but_keep_far_clusters_apart() {
        // The four sides of a square outline, with 3-pixel gaps at the corners.
        let mut m = GrayImage::new(60, 30);
        for t in 3..=17 {
            for (x, y) in [(t, 0), (t, 20), (0, t), (20, t)] {
                m.put_pixel(x + 2, y + 2, Luma([255]));
            }
        }
        // A speck far to the right.
        m.put_pixel(55, 10, Luma([255]));
        let f = fill_cluster_hulls(&m, HULL_GAP);
        assert_eq!(f.get_pixel(12, 12).0[0], 255, "inside the outline");
        assert_eq!(f.get_pixel(40, 12).0[0], 0, "between the clusters");
        assert_eq!(f.get_pixel(55, 10).0[0], 255);
    }

    /// A textured plate (a sine grating) and a frame that shows it through a "lens" (the
    /// texture shifted inside a disc), darkened by a shadow elsewhere.
    fn refraction_and_shadow() -> (RgbImage, RgbImage) {
        let tex = |x: f32, y: f32| (128.0 + 60.0 * (x * 0.7).sin() * (y * 0.5).cos()) as u8;
        let plate = RgbImage::from_fn(80, 40, |x, y| {
            let v = tex(x as f32, y as f32);
            image::Rgb([v, v, v.saturating_add(10)])
        });
        let frame = RgbImage::from_fn(80, 40, |x, y| {
            let (dx, dy) = (x as f32 - 20.0, y as f32 - 20.0);
            if dx * dx + dy * dy < 100.0 {
                let v = tex(x as f32 + 2.3, y as f32 - 1.7);
                image::Rgb([v, v, v.saturating_add(10)])
            } else if x >= 50 {
                let p = plate.get_pixel(x, y).0;
                image::Rgb(p.map(|c| (c as f32 * 0.6) as u8))
            } else {
                *plate.get_pixel(x, y)
            }
        });
        (plate, frame)
    }

    #[test]
    fn structure_sees_refraction_where_colour_barely_does_and_ignores_shadows() {
        let (plate, frame) = refraction_and_shadow();
        let d = structure_difference(&frame, &plate);
        let mean = |img: &GrayImage, keep: &dyn Fn(u32, u32) -> bool| {
            let v: Vec<f32> = img
                .enumerate_pixels()
                .filter(|(x, y, _)| keep(*x, *y))
                .map(|(_, _, p)| p.0[0] as f32)
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let lens = |x: u32, y: u32| (x as f32 - 20.0).powi(2) + (y as f32 - 20.0).powi(2) < 64.0;
        let shadow = |x: u32, _y: u32| x >= 54;
        assert!(mean(&d, &lens) > 40.0, "refraction: {}", mean(&d, &lens));
        assert!(mean(&d, &shadow) < 1.0, "shadow: {}", mean(&d, &shadow));
        // The colour difference calls the shadow fluid.
        let c = difference(&frame, &plate);
        assert!(mean(&c, &shadow) > 30.0);
        let opts = SegmentOptions::for_method(SegmentMethod::Structure);
        let s = segment(&frame, &plate, &opts);
        assert_eq!(s.mask.get_pixel(20, 20).0[0], 255);
        assert_eq!(s.mask.get_pixel(65, 20).0[0], 0);
    }

    #[test]
    fn method_names_parse() {
        assert_eq!("structure".parse(), Ok(SegmentMethod::Structure));
        assert_eq!("colour".parse(), Ok(SegmentMethod::Colour));
        assert_eq!("color".parse(), Ok(SegmentMethod::Colour));
        assert_eq!("learned".parse(), Ok(SegmentMethod::Learned));
        assert!("edges"
            .parse::<SegmentMethod>()
            .unwrap_err()
            .contains("edges"));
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
