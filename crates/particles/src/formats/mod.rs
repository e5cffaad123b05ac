//! Particle file formats: reading any supported file by its extension, and writing
//! numbered frame series ([`FrameWriter`]).
//!
//! Formats (each module cites the layout it follows):
//! - [`ply`]: PLY, binary little/big-endian and ASCII;
//! - [`vtu`]: VTK XML UnstructuredGrid frames, plus a ParaView `.pvd` collection;
//! - [`bgeo`]: Houdini classic BGEO v5 as partio reads and writes it, raw or gzipped;
//! - [`vtk_legacy`]: legacy `.vtk` as SPlisHSPlasH exports particles.
//!
//! Every reader works on the whole file in memory, never panics on malformed input and
//! reports errors as [`FormatError`] naming the file. Every writer goes through
//! [`atomic_write`] and refuses particle sets that fail [`ParticleSet::validate`].

pub mod bgeo;
mod cursor;
pub mod ply;
pub mod vtk_legacy;
pub mod vtu;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::{atomic_write, FormatError, ParticleSet};

/// The formats [`FrameWriter`] can write a frame series in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FrameFormat {
    /// Binary little-endian PLY, one file per frame.
    Ply,
    /// VTK XML `.vtu` per frame plus a `.pvd` series file for ParaView.
    Vtu,
    /// Houdini BGEO v5 (uncompressed), one file per frame.
    Bgeo,
}

impl FrameFormat {
    pub const ALL: [FrameFormat; 3] = [FrameFormat::Ply, FrameFormat::Vtu, FrameFormat::Bgeo];

    /// The file extension of a frame, without the dot.
    pub fn extension(&self) -> &'static str {
        match self {
            FrameFormat::Ply => "ply",
            FrameFormat::Vtu => "vtu",
            FrameFormat::Bgeo => "bgeo",
        }
    }
}

impl fmt::Display for FrameFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.extension())
    }
}

impl FromStr for FrameFormat {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.trim().to_ascii_lowercase();
        FrameFormat::ALL
            .into_iter()
            .find(|f| f.extension() == lower)
            .ok_or_else(|| format!("unknown frame format '{s}' (expected one of: ply, vtu, bgeo)"))
    }
}

/// The particle frames of a simulation folder, sorted by name: files `fluid*` (any case)
/// with an extension [`read_particles`] reads. Possibly none.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| FormatError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .to_ascii_lowercase();
            n.starts_with("fluid")
                && [".ply", ".vtu", ".bgeo", ".bgeo.gz", ".vtk"]
                    .iter()
                    .any(|e| n.ends_with(e))
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Reads a particle file, choosing the reader by extension: `.ply`, `.vtu` (as written by
/// [`vtu::write`]), `.vtk` (legacy, as SPlisHSPlasH writes), `.bgeo` or `.bgeo.gz`
/// (raw or gzipped either way). The result has passed [`ParticleSet::validate`].
pub fn read_particles(path: &Path) -> Result<ParticleSet, FormatError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let set = if name.ends_with(".bgeo.gz") || name.ends_with(".bgeo") {
        bgeo::read(path)?
    } else if name.ends_with(".ply") {
        ply::read(path)?
    } else if name.ends_with(".vtu") {
        vtu::read(path)?
    } else if name.ends_with(".vtk") {
        vtk_legacy::read(path)?
    } else {
        return Err(FormatError::UnknownFormat {
            path: path.to_path_buf(),
        });
    };
    set.validate().map_err(|m| FormatError::invalid(path, m))?;
    Ok(set)
}

/// Writes a particle file, choosing the writer by extension as [`read_particles`] chooses
/// the reader: `.ply`, `.vtu`, `.vtk` (SPlisHSPlasH's legacy binary layout), `.bgeo` or
/// `.bgeo.gz` (gzipped).
pub fn write_particles(path: &Path, set: &ParticleSet) -> Result<(), FormatError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if name.ends_with(".ply") {
        ply::write(path, set)
    } else if name.ends_with(".vtu") {
        vtu::write(path, set)
    } else if name.ends_with(".vtk") {
        vtk_legacy::write(path, set)
    } else if name.ends_with(".bgeo.gz") {
        bgeo::write(path, set, true)
    } else if name.ends_with(".bgeo") {
        bgeo::write(path, set, false)
    } else {
        Err(FormatError::UnknownFormat {
            path: path.to_path_buf(),
        })
    }
}

/// Writes numbered frames `{prefix}_{index:05}.{ext}` into a folder. For [`FrameFormat::Vtu`]
/// it also rewrites `{prefix}.pvd` after every frame, so an interrupted run still leaves a
/// ParaView series of the frames written so far.
#[derive(Debug)]
pub struct FrameWriter {
    dir: PathBuf,
    format: FrameFormat,
    prefix: String,
    paths: Vec<PathBuf>,
    /// (index, time, file name relative to `dir`), sorted by index.
    series: Vec<(usize, f64, String)>,
}

impl FrameWriter {
    /// Creates `dir` (and its parents) if needed. The prefix must be a plain file-name
    /// part: not empty, no path separators.
    pub fn new(dir: &Path, format: FrameFormat, prefix: &str) -> Result<Self, FormatError> {
        if prefix.is_empty() || prefix.contains(['/', '\\']) || prefix == "." || prefix == ".." {
            return Err(FormatError::invalid(
                dir,
                format!("frame prefix '{prefix}' must be a non-empty name without path separators"),
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| FormatError::io(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            format,
            prefix: prefix.to_string(),
            paths: Vec::new(),
            series: Vec::new(),
        })
    }

    pub fn format(&self) -> FrameFormat {
        self.format
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The path of the `.pvd` series file (written only for [`FrameFormat::Vtu`]).
    pub fn pvd_path(&self) -> PathBuf {
        self.dir.join(format!("{}.pvd", self.prefix))
    }

    /// Writes frame `index` at simulation time `time` (seconds) and returns its path.
    /// Writing an index again replaces that frame.
    pub fn write_frame(
        &mut self,
        index: usize,
        time: f64,
        set: &ParticleSet,
    ) -> Result<PathBuf, FormatError> {
        let name = format!("{}_{index:05}.{}", self.prefix, self.format.extension());
        let path = self.dir.join(&name);
        if !time.is_finite() {
            return Err(FormatError::invalid(
                &path,
                format!("frame time {time} is not finite"),
            ));
        }
        match self.format {
            FrameFormat::Ply => ply::write(&path, set)?,
            FrameFormat::Vtu => vtu::write(&path, set)?,
            FrameFormat::Bgeo => bgeo::write(&path, set, false)?,
        }
        self.register(index, time, name, &path);
        if self.format == FrameFormat::Vtu {
            let pvd = self.pvd_path();
            vtu::write_pvd(&pvd, self.series.iter().map(|(_, t, n)| (*t, n.as_str())))?;
        }
        Ok(path)
    }

    /// Takes over frame `index` at `time` written by an earlier run into this folder (when a
    /// run resumes), so that it is listed in the `.pvd` series again.
    pub fn adopt(&mut self, index: usize, time: f64) -> Result<PathBuf, FormatError> {
        let name = format!("{}_{index:05}.{}", self.prefix, self.format.extension());
        let path = self.dir.join(&name);
        if !path.is_file() {
            return Err(FormatError::invalid(
                &path,
                "frame of the earlier run is missing; cannot resume",
            ));
        }
        self.register(index, time, name, &path);
        Ok(path)
    }

    /// Records frame `index` in the path list and the series (replacing an earlier entry).
    fn register(&mut self, index: usize, time: f64, name: String, path: &Path) {
        if !self.paths.iter().any(|p| p == path) {
            self.paths.push(path.to_path_buf());
        }
        match self.series.binary_search_by_key(&index, |e| e.0) {
            Ok(i) => self.series[i] = (index, time, name),
            Err(i) => self.series.insert(i, (index, time, name)),
        }
    }

    /// The frames written so far, in the order they were first written.
    pub fn paths(&self) -> &[PathBuf] {
        &self.paths
    }
}

/// Fails with a "cannot write" error unless the set is consistent and finite.
pub(crate) fn check_writable(path: &Path, set: &ParticleSet) -> Result<(), FormatError> {
    set.validate()
        .map_err(|m| FormatError::invalid(path, format!("cannot write particle set: {m}")))
}

/// Writes through [`atomic_write`], naming the file in any I/O error.
pub(crate) fn write_atomically<F>(path: &Path, f: F) -> Result<(), FormatError>
where
    F: FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
{
    atomic_write(path, f).map_err(|e| FormatError::io(path, e))
}

/// Reads a whole file, naming it in any I/O error.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, FormatError> {
    std::fs::read(path).map_err(|e| FormatError::io(path, e))
}

/// Validates a set just read and sorts it by `ids` when given (stable, so equal ids
/// keep file order).
pub(crate) fn finish_read(
    path: &Path,
    set: ParticleSet,
    ids: Option<Vec<f64>>,
) -> Result<ParticleSet, FormatError> {
    set.validate().map_err(|m| FormatError::invalid(path, m))?;
    let Some(ids) = ids else {
        return Ok(set);
    };
    if ids.len() != set.len() {
        return Err(FormatError::invalid(
            path,
            format!("id has {} entries for {} particles", ids.len(), set.len()),
        ));
    }
    if ids.windows(2).all(|w| w[0] <= w[1]) {
        return Ok(set);
    }
    let mut order: Vec<usize> = (0..ids.len()).collect();
    order.sort_by(|&a, &b| ids[a].total_cmp(&ids[b]));
    Ok(set.permuted(&order))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_format_parses_and_displays() {
        for f in FrameFormat::ALL {
            assert_eq!(f.to_string().parse::<FrameFormat>().unwrap(), f);
        }
        assert_eq!("VTU".parse::<FrameFormat>().unwrap(), FrameFormat::Vtu);
        let e = "obj".parse::<FrameFormat>().unwrap_err();
        assert!(e.contains("ply") && e.contains("vtu") && e.contains("bgeo") && e.contains("obj"));
    }

    #[test]
    fn unknown_extension() {
        let e = read_particles(Path::new("/nowhere/frame.xyz")).unwrap_err();
        assert!(matches!(e, FormatError::UnknownFormat { .. }));
        assert!(e.to_string().contains("/nowhere/frame.xyz"));
    }

    #[test]
    fn write_particles_chooses_the_writer_by_extension() {
        let dir = tempfile::tempdir().unwrap();
        let set = ParticleSet {
            positions: vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
            velocities: Some(vec![[0.5; 3], [-0.5; 3]]),
            ..Default::default()
        };
        for name in ["a.ply", "a.vtu", "a.vtk", "a.bgeo", "a.BGEO.GZ"] {
            let path = dir.path().join(name);
            write_particles(&path, &set).unwrap();
            let back = read_particles(&path).unwrap();
            assert_eq!(back.positions, set.positions, "{name}");
            assert_eq!(back.velocities, set.velocities, "{name}");
        }
        let gz = std::fs::read(dir.path().join("a.BGEO.GZ")).unwrap();
        assert_eq!(&gz[..2], &[0x1f, 0x8b], "gzipped");
        let e = write_particles(&dir.path().join("a.xyz"), &set).unwrap_err();
        assert!(matches!(e, FormatError::UnknownFormat { .. }));
        assert!(!dir.path().join("a.xyz").exists());
    }

    #[test]
    fn missing_file_names_the_file() {
        let e = read_particles(Path::new("/nowhere/frame.ply")).unwrap_err();
        assert!(matches!(e, FormatError::Io { .. }));
        assert!(e.to_string().contains("/nowhere/frame.ply"));
    }

    #[test]
    fn sorting_by_id() {
        let set = ParticleSet {
            positions: vec![[2.0; 3], [0.0; 3], [1.0; 3]],
            density: Some(vec![20.0, 0.0, 10.0]),
            ..Default::default()
        };
        let out = finish_read(Path::new("f"), set, Some(vec![2.0, 0.0, 1.0])).unwrap();
        assert_eq!(out.positions, vec![[0.0; 3], [1.0; 3], [2.0; 3]]);
        assert_eq!(out.density, Some(vec![0.0, 10.0, 20.0]));
    }
}
