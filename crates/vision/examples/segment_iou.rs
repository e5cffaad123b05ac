//! Mask IoU of a learned segmenter on clip folders, before and after the mask clean-up,
//! for choosing the clean-up's opening and closing (bench/pathtraced/results.md):
//!
//! ```text
//! cargo run --release -p rivulet-vision --example segment_iou -- MODEL[,MODEL...] CLIP...
//! OPEN=0 CLOSE=1 cargo run ...   # the opening and closing radii (default: --segment learned's)
//! ```
//!
//! Several comma-separated models are averaged, as `--segment-model` averages them, and
//! `default` is the shipped pair. "raw" thresholds the probability at ½; "clean" is
//! `--segment learned`'s whole mask; "temporal" thresholds a three-frame mean of the
//! probabilities, the neighbours weighted `TEMPORAL` each (default 0.25), to see whether
//! masks made consistent over time would gain.

use std::path::Path;

use rivulet_vision::images::{read_mask, read_rgb};
use rivulet_vision::metrics::mask_iou;
use rivulet_vision::segment::{segment_map, SegmentEnsemble, SegmentMethod, SegmentOptions};

fn radius(var: &str, default: u8) -> u8 {
    std::env::var(var)
        .ok()
        .map_or(default, |v| v.parse().expect("a radius"))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [model, clips @ ..] = &args[..] else {
        return Err("usage: segment_iou MODEL[,MODEL...] CLIP...".into());
    };
    let mut opts = SegmentOptions::for_method_with_model(SegmentMethod::Learned, model)?;
    opts.open_radius = radius("OPEN", opts.open_radius);
    opts.close_radius = radius("CLOSE", opts.close_radius);
    let probability = opts
        .learned
        .clone()
        .unwrap_or_else(|| std::sync::Arc::new(SegmentEnsemble::shipped().clone()));
    let side: f32 = std::env::var("TEMPORAL")
        .ok()
        .map_or(0.25, |v| v.parse().expect("a weight"));
    let (mut raw_sum, mut clean_sum, mut temporal_sum) = (0.0, 0.0, 0.0);
    for clip in clips {
        let dir = Path::new(clip);
        let plate = read_rgb(&dir.join("background/background.png"))?;
        let frames = rivulet_vision::images::list_frames(dir)?;
        let masks = rivulet_vision::images::list_frames(&dir.join("masks"))?;
        let (mut raw, mut clean, mut temporal) = (0.0, 0.0, 0.0);
        let (mut maps, mut truths) = (Vec::new(), Vec::new());
        for (f, m) in frames.iter().zip(&masks) {
            let (frame, truth) = (read_rgb(f)?, read_mask(m)?);
            let map = probability.probability_map(&frame, &plate);
            clean += mask_iou(&segment_map(&map, &opts).mask, &truth);
            maps.push(map);
            truths.push(truth);
        }
        let half = |p: &image::GrayImage| {
            image::GrayImage::from_fn(p.width(), p.height(), |x, y| {
                image::Luma([if p.get_pixel(x, y).0[0] > 127 { 255 } else { 0 }])
            })
        };
        for (k, (p, truth)) in maps.iter().zip(&truths).enumerate() {
            raw += mask_iou(&half(p), truth);
            let (a, b) = (
                &maps[k.saturating_sub(1)],
                &maps[(k + 1).min(maps.len() - 1)],
            );
            let mean = image::GrayImage::from_fn(p.width(), p.height(), |x, y| {
                let v = |m: &image::GrayImage| m.get_pixel(x, y).0[0] as f32;
                image::Luma([((1.0 - 2.0 * side) * v(p) + side * (v(a) + v(b))).round() as u8])
            });
            temporal += mask_iou(&half(&mean), truth);
        }
        let n = frames.len().max(1) as f64;
        println!(
            "{} raw {:.3} clean {:.3} temporal {:.3}",
            dir.file_name().unwrap_or_default().to_string_lossy(),
            raw / n,
            clean / n,
            temporal / n
        );
        raw_sum += raw / n;
        clean_sum += clean / n;
        temporal_sum += temporal / n;
    }
    let n = clips.len().max(1) as f64;
    println!(
        "mean raw {:.3} clean {:.3} temporal {:.3}",
        raw_sum / n,
        clean_sum / n,
        temporal_sum / n
    );
    Ok(())
}
