//! The scene file format and its validation.

use std::path::{Path, PathBuf};

use glam::{Affine3A, EulerRot, Quat, Vec3};
use rivulet_geometry::{GeometryError, Primitive};
use rivulet_sph::SolverSettings;
use serde::{Deserialize, Serialize};

/// A problem with a scene. Every message names the scene file and the table at fault.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: {what}: {message}")]
    Invalid {
        path: PathBuf,
        what: String,
        message: String,
    },
    #[error("{path}: {what}: {source}")]
    Geometry {
        path: PathBuf,
        what: String,
        #[source]
        source: GeometryError,
    },
}

/// A shape: a primitive (`shape = "box"` and its parameters) or a mesh (`mesh = "x.obj"`).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ShapeSpec {
    pub shape: Option<String>,
    pub mesh: Option<PathBuf>,
    pub size: Option<[f32; 3]>,
    pub radius: Option<f32>,
    pub height: Option<f32>,
    pub major_radius: Option<f32>,
    pub minor_radius: Option<f32>,
    pub angle_deg: Option<f32>,
}

/// Where a shape goes: the centre of its bounding box, a rotation (XYZ Euler angles in
/// degrees, applied about that centre) and a uniform scale.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TransformSpec {
    #[serde(default)]
    pub position: [f32; 3],
    #[serde(default)]
    pub rotation: [f32; 3],
    #[serde(default = "one")]
    pub scale: f32,
}

fn one() -> f32 {
    1.0
}

impl Default for TransformSpec {
    fn default() -> Self {
        Self {
            position: [0.0; 3],
            rotation: [0.0; 3],
            scale: 1.0,
        }
    }
}

impl TransformSpec {
    /// Rotation and translation (the scale is applied to the shape itself, so that
    /// primitives are sampled on an unscaled lattice).
    pub fn rigid(&self) -> Affine3A {
        let r = self.rotation.map(f32::to_radians);
        Affine3A::from_rotation_translation(
            Quat::from_euler(EulerRot::XYZ, r[0], r[1], r[2]),
            Vec3::from(self.position),
        )
    }
}

/// The container: `shape = "box"` with `min`/`max`, or `mesh = "tank.obj"` in world
/// coordinates whose normals point into the fluid (a closed mesh with outward normals is
/// flipped automatically).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ContainerSpec {
    pub shape: Option<String>,
    pub min: Option<[f32; 3]>,
    pub max: Option<[f32; 3]>,
    pub mesh: Option<PathBuf>,
}

/// A static obstacle: a primitive or mesh with a transform. Its outward normals face the
/// fluid.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    #[serde(flatten)]
    pub shape: ShapeSpec,
    #[serde(flatten)]
    pub transform: TransformSpec,
}

/// Any solid given as an OBJ already in world coordinates, faces oriented so that normals
/// point into the fluid. This is how scenes come in from other tools.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoundarySpec {
    pub mesh: PathBuf,
}

/// A fluid body.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FluidSpec {
    #[serde(flatten)]
    pub shape: ShapeSpec,
    #[serde(flatten)]
    pub transform: TransformSpec,
    #[serde(default)]
    pub velocity: [f32; 3],
    /// Rest density, kg/m³.
    #[serde(default = "water_density")]
    pub density: f32,
    /// Kinematic viscosity, m²/s (Weiler 2018).
    #[serde(default = "water_viscosity")]
    pub viscosity: f32,
}

fn water_density() -> f32 {
    1000.0
}

fn water_viscosity() -> f32 {
    0.01
}

/// A scene file.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    #[serde(default)]
    pub name: String,
    /// Simulated seconds. Only a simulation needs it: a scene that describes only the
    /// solids (for `run`, `predict`, `reconstruct`, where the fluid comes from a video or a
    /// particle file) may leave it out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration: Option<f64>,
    /// Frames written per simulated second.
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Seed of the boundary sampling.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub solver: SolverSettings,
    pub container: ContainerSpec,
    #[serde(default, rename = "obstacle")]
    pub obstacles: Vec<ObstacleSpec>,
    #[serde(default, rename = "boundary")]
    pub boundaries: Vec<BoundarySpec>,
    #[serde(default, rename = "fluid")]
    pub fluids: Vec<FluidSpec>,
    /// Where the scene came from; relative mesh paths resolve against its folder.
    #[serde(skip)]
    pub source: PathBuf,
    /// The most particles (fluid and boundary) building may sample; `None`:
    /// [`DEFAULT_PARTICLE_LIMIT`](crate::DEFAULT_PARTICLE_LIMIT). Not part of the file: a
    /// command-line setting (`--max-particles`).
    #[serde(skip)]
    pub particle_limit: Option<u64>,
}

fn default_fps() -> f64 {
    50.0
}

impl Scene {
    /// Reads and validates a scene file.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates scene text; `source` names it in errors and anchors relative
    /// mesh paths.
    pub fn from_toml(text: &str, source: &Path) -> Result<Scene, SceneError> {
        let mut scene: Scene = toml::from_str(text).map_err(|e| SceneError::Parse {
            path: source.to_path_buf(),
            // toml's message carries the line and column.
            message: e.to_string().trim_end().to_string(),
        })?;
        scene.source = source.to_path_buf();
        if scene.name.is_empty() {
            scene.name = source
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "scene".into());
        }
        scene.validate()?;
        Ok(scene)
    }

    /// The scene as TOML (for dataset metadata and reproducibility).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    pub(crate) fn invalid(
        &self,
        what: impl Into<String>,
        message: impl Into<String>,
    ) -> SceneError {
        SceneError::Invalid {
            path: self.source.clone(),
            what: what.into(),
            message: message.into(),
        }
    }

    pub(crate) fn geometry(&self, what: impl Into<String>, source: GeometryError) -> SceneError {
        SceneError::Geometry {
            path: self.source.clone(),
            what: what.into(),
            source,
        }
    }

    /// Resolves a mesh path against the scene's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.source.parent().unwrap_or(Path::new(".")).join(p)
        }
    }

    /// Drops the obstacles whose OBJ file no longer exists and returns their paths, so that
    /// a scene kept in a dataset record that outlived its meshes still gives the container
    /// and its other obstacles (for penetration counts).
    pub fn drop_missing_obstacle_meshes(&mut self) -> Vec<PathBuf> {
        let mut missing = Vec::new();
        let source = self.source.clone();
        self.obstacles.retain(|o| match &o.shape.mesh {
            Some(m) => {
                let path = if m.is_absolute() {
                    m.clone()
                } else {
                    source.parent().unwrap_or(Path::new(".")).join(m)
                };
                let exists = path.exists();
                if !exists {
                    missing.push(path);
                }
                exists
            }
            None => true,
        });
        missing
    }

    /// The simulated seconds, for a simulation: an error when the scene gives none.
    pub fn duration(&self) -> Result<f64, SceneError> {
        self.duration.ok_or_else(|| {
            self.invalid(
                "duration",
                "missing: a simulation needs `duration = SECONDS` (or --seconds)",
            )
        })
    }

    /// Checks what a simulation needs beyond [`Scene::validate`]: a duration and at least
    /// one fluid body. Scenes for `run`, `predict` and `reconstruct` may describe only the
    /// solids.
    pub fn validate_simulation(&self) -> Result<(), SceneError> {
        self.duration()?;
        if self.fluids.is_empty() {
            return Err(self.invalid(
                "[[fluid]]",
                "the scene has no fluid body (a simulation needs one; scenes for run, predict and reconstruct may describe only the solids)",
            ));
        }
        Ok(())
    }

    /// Checks values that the TOML types allow but physics does not. A scene without
    /// fluid bodies or duration is valid: see [`Scene::validate_simulation`].
    pub fn validate(&self) -> Result<(), SceneError> {
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(self.invalid("duration", format!("must be positive, got {d}")));
            }
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(self.invalid("fps", format!("must be positive, got {}", self.fps)));
        }
        self.solver
            .validate()
            .map_err(|m| self.invalid("[solver]", m))?;
        self.check_ranges()?;
        self.container_bounds_spec()?;
        for (i, f) in self.fluids.iter().enumerate() {
            let what = format!("fluid[{i}]");
            self.check_transform(&what, &f.transform)?;
            if f.shape.mesh.is_none() {
                self.primitive(&what, &f.shape)?;
            }
            if !(f.density.is_finite() && f.density > 0.0) {
                return Err(self.invalid(
                    &what,
                    format!("density must be positive, got {}", f.density),
                ));
            }
            if !(f.viscosity.is_finite() && f.viscosity >= 0.0) {
                return Err(self.invalid(
                    &what,
                    format!("viscosity must be non-negative, got {}", f.viscosity),
                ));
            }
            if f.velocity.iter().any(|v| !v.is_finite()) {
                return Err(self.invalid(&what, "velocity must be finite"));
            }
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let what = format!("obstacle[{i}]");
            self.check_transform(&what, &o.transform)?;
            if o.shape.mesh.is_none() {
                self.primitive(&what, &o.shape)?;
            }
        }
        Ok(())
    }

    fn check_transform(&self, what: &str, t: &TransformSpec) -> Result<(), SceneError> {
        if !(t.scale.is_finite() && t.scale > 0.0) {
            return Err(self.invalid(what, format!("scale must be positive, got {}", t.scale)));
        }
        if t.position.iter().chain(&t.rotation).any(|v| !v.is_finite()) {
            return Err(self.invalid(what, "position and rotation must be finite"));
        }
        Ok(())
    }

    /// The container box's corners, if the container is a box.
    pub(crate) fn container_bounds_spec(&self) -> Result<Option<(Vec3, Vec3)>, SceneError> {
        let c = &self.container;
        match (&c.shape, &c.mesh) {
            (Some(_), Some(_)) => {
                Err(self.invalid("[container]", "give either `shape` or `mesh`, not both"))
            }
            (None, Some(_)) => Ok(None),
            (Some(s), None) if s == "box" => {
                let (Some(min), Some(max)) = (c.min, c.max) else {
                    return Err(
                        self.invalid("[container]", "a box container needs `min` and `max`")
                    );
                };
                let (min, max) = (Vec3::from(min), Vec3::from(max));
                if !(min.is_finite() && max.is_finite()) || min.cmpge(max).any() {
                    return Err(self.invalid(
                        "[container]",
                        format!("`min` {min} must be below `max` {max} on every axis"),
                    ));
                }
                Ok(Some((min, max)))
            }
            (Some(s), None) => Err(self.invalid(
                "[container]",
                format!("unknown container shape '{s}' (expected \"box\", or give `mesh`)"),
            )),
            (None, None) => Err(self.invalid(
                "[container]",
                "needs `shape = \"box\"` with `min`/`max`, or `mesh = \"PATH.obj\"`",
            )),
        }
    }

    /// The primitive a shape table describes, with the scale applied to its dimensions.
    pub fn primitive(&self, what: &str, s: &ShapeSpec) -> Result<Primitive, SceneError> {
        self.primitive_scaled(what, s, 1.0)
    }

    pub(crate) fn primitive_scaled(
        &self,
        what: &str,
        s: &ShapeSpec,
        scale: f32,
    ) -> Result<Primitive, SceneError> {
        let Some(name) = &s.shape else {
            return Err(self.invalid(what, "needs `shape = \"...\"` (box, sphere, hemisphere, torus, spherical_wedge, cylinder) or `mesh = \"PATH.obj\"`"));
        };
        let need = |field: &str, v: Option<f32>| {
            v.ok_or_else(|| self.invalid(what, format!("shape '{name}' needs `{field}`")))
        };
        let p = match name.as_str() {
            "box" => Primitive::Box {
                size: s
                    .size
                    .ok_or_else(|| self.invalid(what, "shape 'box' needs `size = [x, y, z]`"))?
                    .map(|v| v * scale),
            },
            "sphere" => Primitive::Sphere { radius: need("radius", s.radius)? * scale },
            "hemisphere" => Primitive::Hemisphere { radius: need("radius", s.radius)? * scale },
            "torus" | "donut" => Primitive::Torus {
                major_radius: need("major_radius", s.major_radius)? * scale,
                minor_radius: need("minor_radius", s.minor_radius)? * scale,
            },
            "spherical_wedge" => Primitive::SphericalWedge {
                radius: need("radius", s.radius)? * scale,
                angle_deg: s.angle_deg.unwrap_or(90.0),
            },
            "cylinder" => Primitive::Cylinder {
                radius: need("radius", s.radius)? * scale,
                height: need("height", s.height)? * scale,
            },
            other => {
                return Err(self.invalid(what, format!("unknown shape '{other}' (expected box, sphere, hemisphere, torus, spherical_wedge or cylinder)")))
            }
        };
        p.validate().map_err(|e| self.geometry(what, e))?;
        Ok(p)
    }
}
