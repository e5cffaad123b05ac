//! The scenes that ship inside the binary (the files in the repository's `scenes/`), and
//! the lookup that the command line and the pipelines share: a path if one exists, else a
//! built-in name.

use std::path::Path;

use crate::{Scene, SceneError};

/// Every built-in scene: its name and its TOML text.
pub const SCENES: &[(&str, &str)] = &[
    ("dam_break", include_str!("../../../scenes/dam_break.toml")),
    (
        "falling_hemisphere",
        include_str!("../../../scenes/falling_hemisphere.toml"),
    ),
    (
        "falling_block",
        include_str!("../../../scenes/falling_block.toml"),
    ),
    (
        "falling_donut",
        include_str!("../../../scenes/falling_donut.toml"),
    ),
    (
        "falling_wedge",
        include_str!("../../../scenes/falling_wedge.toml"),
    ),
    (
        "cube_obstacles",
        include_str!("../../../scenes/cube_obstacles.toml"),
    ),
];

/// The four falling shapes of the paper's Tables 1 and 2.
pub const FALLING_SHAPES: [&str; 4] = [
    "falling_hemisphere",
    "falling_block",
    "falling_donut",
    "falling_wedge",
];

/// The TOML text of built-in scene `name`.
pub fn builtin_text(name: &str) -> Option<&'static str> {
    SCENES.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

impl Scene {
    /// The built-in scene `name`; its source reads `builtin:NAME` in messages.
    pub fn builtin(name: &str) -> Option<Result<Scene, SceneError>> {
        let text = builtin_text(name)?;
        Some(Scene::from_toml(
            text,
            Path::new(&format!("builtin:{name}")),
        ))
    }

    /// A scene file if `name` is an existing path, else the built-in scene of that name.
    /// A name that looks like a path (`.toml`, a `/`) and does not exist is a missing file;
    /// any other unknown name lists the built-in scenes.
    pub fn load_or_builtin(name: &str) -> Result<Scene, SceneError> {
        let path = Path::new(name);
        if path.exists() {
            return Scene::load(path);
        }
        if let Some(scene) = Scene::builtin(name) {
            return scene;
        }
        let message = if name.ends_with(".toml") || name.contains('/') {
            "scene file not found".to_string()
        } else {
            let names: Vec<&str> = SCENES.iter().map(|(n, _)| *n).collect();
            format!(
                "no such scene file, and not a built-in scene ({})",
                names.join(", ")
            )
        };
        Err(SceneError::Parse {
            path: path.to_path_buf(),
            message,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_scene_parses_and_validates() {
        for (name, _) in SCENES {
            let scene = Scene::load_or_builtin(name).unwrap();
            scene.validate().unwrap();
        }
        for name in FALLING_SHAPES {
            assert!(builtin_text(name).is_some(), "{name}");
        }
    }

    #[test]
    fn unknown_names_are_refused_by_name() {
        let e = Scene::load_or_builtin("no_such_scene")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("no_such_scene: "), "{e}");
        assert!(e.contains("dam_break"), "{e}");
        let e = Scene::load_or_builtin("missing/scene.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "missing/scene.toml: scene file not found");
    }
}
