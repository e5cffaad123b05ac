//! Frames, depth maps and masks on disk. Every error names the file.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{GrayImage, ImageBuffer, ImageFormat, Luma, RgbImage};
use rivulet_particles::atomic_write;

use crate::VisionError;

/// A depth map: planar camera z in metres, row-major; 0 where nothing was seen.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub z: Vec<f32>,
}

impl DepthMap {
    pub fn at(&self, x: u32, y: u32) -> f32 {
        self.z[(y * self.width + x) as usize]
    }
}

/// The image files (PNG, JPEG) of a folder, sorted by name. An empty or unreadable folder is
/// an error naming it.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>, VisionError> {
    let entries = std::fs::read_dir(dir).map_err(|e| VisionError::io(dir, e))?;
    let mut out = Vec::new();
    for e in entries {
        let p = e.map_err(|e| VisionError::io(dir, e))?.path();
        let ext = p
            .extension()
            .map(|e| e.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        if p.is_file() && matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(VisionError::invalid(
            dir,
            "no PNG or JPEG frames in this folder",
        ));
    }
    Ok(out)
}

fn open(path: &Path) -> Result<image::DynamicImage, VisionError> {
    decode(
        &std::fs::read(path).map_err(|e| VisionError::io(path, e))?,
        path,
    )
}

/// Decodes an image by its content (PNG, JPEG), within the image crate's default memory
/// limits (512 MiB), so a header claiming a huge size is an error, not an allocation.
fn decode(bytes: &[u8], path: &Path) -> Result<image::DynamicImage, VisionError> {
    image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| VisionError::io(path, e))?
        .decode()
        .map_err(|e| VisionError::invalid(path, format!("cannot decode image: {e}")))
}

/// Reads a colour frame.
pub fn read_rgb(path: &Path) -> Result<RgbImage, VisionError> {
    Ok(open(path)?.to_rgb8())
}

/// [`read_rgb`] on bytes already in memory; `path` only names them in errors.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage, VisionError> {
    Ok(decode(bytes, path)?.to_rgb8())
}

/// Reads a mask: any non-zero pixel is fluid.
pub fn read_mask(path: &Path) -> Result<GrayImage, VisionError> {
    let mut m = open(path)?.to_luma8();
    m.pixels_mut()
        .for_each(|p| p.0[0] = if p.0[0] > 0 { 255 } else { 0 });
    Ok(m)
}

/// Reads a 16-bit depth PNG in millimetres.
pub fn read_depth(path: &Path) -> Result<DepthMap, VisionError> {
    decode_depth(
        &std::fs::read(path).map_err(|e| VisionError::io(path, e))?,
        path,
    )
}

/// [`read_depth`] on bytes already in memory; `path` only names them in errors.
pub fn decode_depth(bytes: &[u8], path: &Path) -> Result<DepthMap, VisionError> {
    let img = decode(bytes, path)?;
    if !matches!(img, image::DynamicImage::ImageLuma16(_)) {
        return Err(VisionError::invalid(
            path,
            format!(
                "depth must be a 16-bit greyscale PNG in millimetres, found {:?}",
                img.color()
            ),
        ));
    }
    let d = img.to_luma16();
    Ok(DepthMap {
        width: d.width(),
        height: d.height(),
        z: d.pixels().map(|p| p.0[0] as f32 * 1e-3).collect(),
    })
}

fn encode_png(
    path: &Path,
    encode: impl FnOnce(&mut Cursor<Vec<u8>>) -> image::ImageResult<()>,
) -> Result<(), VisionError> {
    let mut buf = Cursor::new(Vec::new());
    encode(&mut buf).map_err(|e| VisionError::invalid(path, format!("cannot encode PNG: {e}")))?;
    let bytes = buf.into_inner();
    atomic_write(path, |w| w.write_all(&bytes)).map_err(|e| VisionError::io(path, e))
}

/// Writes an RGB PNG atomically.
pub fn write_rgb(path: &Path, img: &RgbImage) -> Result<(), VisionError> {
    encode_png(path, |b| img.write_to(b, ImageFormat::Png))
}

/// Writes an 8-bit greyscale PNG (a mask) atomically.
pub fn write_gray(path: &Path, img: &GrayImage) -> Result<(), VisionError> {
    encode_png(path, |b| img.write_to(b, ImageFormat::Png))
}

/// Writes a depth map as a 16-bit PNG in millimetres (clamped to 65.535 m; 0 = nothing).
pub fn write_depth(path: &Path, d: &DepthMap) -> Result<(), VisionError> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(d.width, d.height, |x, y| {
        Luma([(d.at(x, y) * 1e3).round().clamp(0.0, 65535.0) as u16])
    });
    encode_png(path, |b| img.write_to(b, ImageFormat::Png))
}
