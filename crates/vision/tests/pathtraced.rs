//! Segmentation on path-traced clips of refractive water and opaque liquid (Blender Cycles;
//! `bench/pathtraced/make_clips.py`), against their true masks. The clips are of the "tune"
//! split: they may be used to choose methods (and the shipped learned segmenter was trained
//! on them), unlike the held-out clips.

use std::path::{Path, PathBuf};

use rivulet_vision::images::{read_mask, read_rgb};
use rivulet_vision::metrics::mask_iou;
use rivulet_vision::segment::{segment, SegmentMethod, SegmentOptions};

fn clip(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../bench/pathtraced/clips")
        .join(name)
}

fn mean_iou(dir: &Path, method: SegmentMethod) -> f64 {
    let plate = read_rgb(&dir.join("background/background.png")).unwrap();
    let opts = SegmentOptions::for_method(method);
    let mut sum = 0.0;
    for k in 0..20 {
        let frame = read_rgb(&dir.join(format!("frame_{k:05}.png"))).unwrap();
        let truth = read_mask(&dir.join(format!("masks/mask_{k:05}.png"))).unwrap();
        sum += mask_iou(&segment(&frame, &plate, &opts).mask, &truth);
    }
    sum / 20.0
}

#[test]
fn structure_segmentation_sees_tinted_water_that_the_colour_difference_misses() {
    let dir = clip("tinted_hemisphere");
    let colour = mean_iou(&dir, SegmentMethod::Colour);
    let structure = mean_iou(&dir, SegmentMethod::Structure);
    // Measured when written: colour 0.56, structure 0.81.
    assert!(structure >= 0.75, "structure {structure:.3}");
    assert!(
        structure >= colour + 0.15,
        "structure {structure:.3}, colour {colour:.3}"
    );
}

#[test]
fn both_methods_segment_opaque_liquid() {
    let dir = clip("opaque_wedge");
    for m in [SegmentMethod::Colour, SegmentMethod::Structure] {
        let iou = mean_iou(&dir, m);
        // Measured when written: colour 0.92, structure 0.79 (it merges the spray).
        assert!(iou >= 0.75, "{m:?}: {iou:.3}");
    }
}

#[test]
fn the_shipped_learned_segmenter_sees_clear_water_that_the_hand_made_cues_miss() {
    // In-sample: the shipped segmenter was trained on this clip (the held-out figures are
    // in bench/pathtraced/results.md).
    let dir = clip("clear_hemisphere");
    let structure = mean_iou(&dir, SegmentMethod::Structure);
    let learned = mean_iou(&dir, SegmentMethod::Learned);
    // Measured when written: structure 0.69, learned 0.91 (0.75 with the per-pixel network
    // alone).
    assert!(
        learned >= structure + 0.15,
        "learned {learned:.3}, structure {structure:.3}"
    );
    let opaque = mean_iou(&clip("opaque_wedge"), SegmentMethod::Learned);
    // Measured when written: 0.95.
    assert!(opaque >= 0.9, "opaque_wedge {opaque:.3}");
}
