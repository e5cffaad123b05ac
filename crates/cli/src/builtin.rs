//! The scenes that ship inside the binary (the files in `scenes/`).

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

pub fn find(name: &str) -> Option<&'static str> {
    SCENES.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}
