//! The crate's error type, [`GeometryError`]. Every message names the file or shape at fault.

use std::path::PathBuf;

/// Everything that can go wrong when loading, checking or sampling geometry.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// An OBJ file could not be read or parsed, or holds an unusable mesh.
    #[error("OBJ file {}: {message}", path.display())]
    Obj {
        /// The file that was being loaded.
        path: PathBuf,
        /// What was wrong with it.
        message: String,
    },
    /// A mesh that must be closed (watertight and consistently oriented) is not.
    #[error(
        "{what} is not a closed mesh: {open_edges} open edge(s) (used by one triangle), \
         {non_manifold_edges} non-manifold edge(s) (used by more than two triangles), \
         {misoriented_edges} edge(s) whose two triangles have inconsistent winding"
    )]
    NotClosed {
        /// The mesh (usually a file name or a shape description).
        what: String,
        /// Undirected edges used by exactly one triangle.
        open_edges: usize,
        /// Undirected edges used by three or more triangles.
        non_manifold_edges: usize,
        /// Undirected edges used by two triangles in the same direction.
        misoriented_edges: usize,
    },
    /// A mesh or sampling result has nothing in it.
    #[error("{what} is empty")]
    Empty {
        /// What is empty, and why if known.
        what: String,
    },
    /// A parameter is out of range (non-positive size, NaN, bad index, ...).
    #[error("{what}: {message}")]
    InvalidParameter {
        /// The shape or argument at fault.
        what: String,
        /// What is wrong with it.
        message: String,
    },
}
