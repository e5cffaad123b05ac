//! What a user asks of `rivulet reconstruct` (and of `rivulet run`'s first stage), in the
//! terms they give it: file or built-in names, model names, optional overrides.
//! [`ReconstructRequest::params`] resolves it into [`SequenceParams`], checking what can be
//! checked before any frame is read.

use std::path::PathBuf;

use rivulet_scene::Scene;

use crate::camera::Camera;
use crate::learned::DepthNet;
use crate::mls::MlsOptions;
use crate::outlier::OutlierOptions;
use crate::pipeline::Refine;
use crate::segment::{SegmentMethod, SegmentOptions};
use crate::sequence::{EmptyFrames, FrameSource, SequenceError, SequenceParams};

/// A reconstruction as asked for; `None` fields keep [`SequenceParams::new`]'s defaults.
#[derive(Clone, Debug)]
pub struct ReconstructRequest {
    pub frames: FrameSource,
    /// A camera file, or a built-in camera's name ([`Camera::load_or_builtin`]).
    pub camera: String,
    /// A scene file or a built-in scene's name ([`Scene::load_or_builtin`]).
    pub scene: Option<String>,
    pub depth: Option<PathBuf>,
    pub masks: Option<PathBuf>,
    pub background: Option<PathBuf>,
    /// Particle radius (default: the scene's, else 0.025 m).
    pub radius: Option<f32>,
    /// Particles per frame (default: the scene's fluid count when it has fluid bodies,
    /// else frame 0's at inflation 1).
    pub count: Option<usize>,
    pub mid_depth: Option<f32>,
    pub max_inflation: f32,
    /// MLS refinement; `None` skips it.
    pub mls: Option<MlsOverrides>,
    /// Statistical outlier removal; `None` skips it.
    pub outlier: Option<OutlierOptions>,
    pub segment: SegmentMethod,
    /// The learned segmenter's model (see [`SegmentOptions::for_method_with_model`]).
    pub segment_model: String,
    /// Override the method's closing radius.
    pub close_radius: Option<u8>,
    pub open_radius: u8,
    /// Override the method's least colour difference.
    pub min_difference: Option<u8>,
    /// The learned reconstruction's model ([`DepthNet::by_name`]); `None`: silhouette
    /// inflation.
    pub learned_depth: Option<String>,
    /// Skip frames without fluid instead of repeating the previous frame's particles.
    pub skip_empty: bool,
    pub resume: bool,
}

/// MLS settings beyond [`MlsOptions::for_radius`]'s.
#[derive(Clone, Copy, Debug, Default)]
pub struct MlsOverrides {
    pub search_radius: Option<f32>,
    pub sqr_gauss_param: Option<f32>,
    pub surface_only: Option<f32>,
}

impl ReconstructRequest {
    /// `reconstruct`'s defaults for `frames` seen by `camera`: the shipped models, MLS and
    /// outlier removal on, colour segmentation, silhouette inflation up to 3.
    pub fn new(frames: FrameSource, camera: impl Into<String>) -> ReconstructRequest {
        ReconstructRequest {
            frames,
            camera: camera.into(),
            scene: None,
            depth: None,
            masks: None,
            background: None,
            radius: None,
            count: None,
            mid_depth: None,
            max_inflation: 3.0,
            mls: Some(MlsOverrides::default()),
            outlier: Some(OutlierOptions::default()),
            segment: SegmentMethod::Colour,
            segment_model: "default".into(),
            close_radius: None,
            open_radius: SegmentOptions::default().open_radius,
            min_difference: None,
            learned_depth: None,
            skip_empty: false,
            resume: false,
        }
    }

    /// Loads the camera, scene and models and resolves the defaults. Refuses a camera whose
    /// view does not contain the scene's container (naming the camera) and a radius that
    /// is not positive.
    pub fn params(&self) -> Result<SequenceParams, SequenceError> {
        let camera = Camera::load_or_builtin(&self.camera)?;
        let scene = self
            .scene
            .as_deref()
            .map(Scene::load_or_builtin)
            .transpose()?;
        let mut p = SequenceParams::new(self.frames.clone(), camera, scene)?;
        if let Some((lo, hi)) = p.recon.bounds {
            if !p.camera.view().sees_box(lo, hi) {
                return Err(SequenceError::Input {
                    path: PathBuf::from(&self.camera),
                    message: format!(
                        "the camera's view does not contain the scene's container ({lo} to {hi}); check its position, look_at and fov_y_deg"
                    ),
                });
            }
        }
        let r = self.radius.unwrap_or(p.recon.radius);
        if !(r.is_finite() && r > 0.0) {
            return Err(SequenceError::Invalid(format!(
                "the particle radius must be positive, got {r}"
            )));
        }
        p.recon.radius = r;
        if let Some(d) = self.mid_depth {
            p.recon.mid_depth = d;
        }
        p.recon.max_inflation = self.max_inflation;
        p.count = match (self.count, &p.scene) {
            (Some(n), _) => Some(n),
            (None, Some(s)) if !s.fluids.is_empty() => Some(s.build()?.fluid.positions.len()),
            _ => None,
        };
        p.depth = self.depth.clone();
        p.masks = self.masks.clone();
        p.background = self.background.clone();
        let defaults = SegmentOptions::for_method_with_model(self.segment, &self.segment_model)?;
        p.segment = SegmentOptions {
            open_radius: self.open_radius,
            close_radius: self.close_radius.unwrap_or(defaults.close_radius),
            min_difference: self.min_difference.unwrap_or(defaults.min_difference),
            ..defaults
        };
        p.refine = Refine {
            mls: self.mls.map(|m| {
                let mut mls = MlsOptions::for_radius(r);
                if let Some(radius) = m.search_radius {
                    mls.search_radius = radius;
                }
                mls.sqr_gauss_param = m.sqr_gauss_param;
                mls.surface_only = m.surface_only;
                mls
            }),
            outlier: self.outlier.clone(),
        };
        // A frame without fluid is flagged, not the end of the run (unless skipped).
        p.empty = if self.skip_empty {
            EmptyFrames::Skip
        } else {
            EmptyFrames::Repeat
        };
        p.learned_depth = self
            .learned_depth
            .as_deref()
            .map(DepthNet::by_name)
            .transpose()?;
        p.resume = self.resume;
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_resolve_and_bad_requests_are_refused() {
        let mut req = ReconstructRequest::new(FrameSource::Dir("frames".into()), "front");
        req.scene = Some("falling_block".into());
        let p = req.params().unwrap();
        let scene = Scene::load_or_builtin("falling_block").unwrap();
        assert_eq!(p.count, Some(scene.build().unwrap().fluid.positions.len()));
        assert_eq!(p.recon.radius, scene.solver.particle_radius);
        assert!(p.refine.mls.is_some() && p.refine.outlier.is_some());
        assert!(matches!(p.empty, EmptyFrames::Repeat));

        // A camera that looks away from the container is refused, naming its file.
        let dir = tempfile::tempdir().unwrap();
        let away_camera = dir.path().join("away.toml");
        std::fs::write(
            &away_camera,
            "position = [1.0, 1.0, -5.0]\nlook_at = [1.0, 1.0, -10.0]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 40.0\nwidth = 64\nheight = 48\n",
        )
        .unwrap();
        let mut away = req.clone();
        away.camera = away_camera.to_string_lossy().into_owned();
        let e = away.params().map(|_| ()).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!(
                "{}: the camera's view does not contain",
                away.camera
            )),
            "{e}"
        );

        let mut bad = req.clone();
        bad.radius = Some(0.0);
        assert!(bad.params().is_err());
        let mut model_without_learned = req;
        model_without_learned.segment_model = "/nowhere/model.safetensors".into();
        let e = model_without_learned
            .params()
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/nowhere/model.safetensors: "), "{e}");
    }
}
