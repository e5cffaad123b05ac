//! rivulet-vision owns the first half of the paper's pipeline (§3.1): between frames of a
//! monocular video and 3D fluid particles, in both directions.
//!
//! * [`camera`]: the TOML pinhole camera (position, look-at, up, vertical field of view,
//!   image size), projection and back-projection.
//! * [`render`]: particles → frames. A CPU rasteriser with a z-buffer: particles as shaded
//!   spheres of radius r, the scene's container and obstacles, a checkered floor; colour,
//!   16-bit depth (millimetres, planar camera z) and fluid masks.
//! * [`segment`]: frames → fluid masks without downloaded weights: background model (median
//!   of frames or a clean plate), the colour difference or (for clear water) the change of
//!   local structure, Otsu, morphology, connected components; or the learned segmenter:
//!   the mean of a convolutional U-Net ([`segment_unet`]) and a per-pixel network
//!   ([`segment_net`]), both trained on path-traced footage and shipped in the binary.
//! * [`reconstruct`]: masks (and optional depth or a learned mid-surface) → a volumetric
//!   particle cloud at spacing 2r, with the same particle count in every frame.
//! * [`learned`]: the learned monocular reconstruction (eq. 12–14): a per-pixel network
//!   that predicts where the liquid's middle lies in depth, silhouette inflation's per-pixel
//!   mid-plane; trained on path-traced and own clips, shipped in the binary.
//! * [`mls`]: moving-least-squares refinement with PCL's `MovingLeastSquares` semantics.
//! * [`outlier`]: statistical outlier removal with PCL's `StatisticalOutlierRemoval` semantics.
//! * [`pipeline`]: one frame through carving, MLS and outlier removal at a fixed count.
//! * [`request`]: a reconstruction as a user asks for it (file and model names, overrides),
//!   resolved into [`sequence::SequenceParams`].
//! * [`sequence`]: a whole frame sequence (a folder or a video) through segmentation,
//!   reconstruction and refinement into particle files, with frames that cannot be
//!   reconstructed as asked reconstructed as well as they can be and flagged
//!   ([`sequence::SequenceParams`], [`sequence::reconstruct_sequence`]).
//! * [`metrics`]: Chamfer distance (the paper's eq. 13) and mask IoU.
//! * [`images`]: reading and writing frames, depth and masks, with errors naming the file.
//!
//! Units are metres; y is up; image rows go down.

pub mod camera;
pub mod images;
pub mod learned;
pub mod metrics;
mod mlp;
pub mod mls;
pub mod outlier;
pub mod pipeline;
pub mod reconstruct;
pub mod render;
pub mod request;
pub mod segment;
pub mod segment_net;
pub mod segment_unet;
pub mod sequence;

pub use camera::Camera;
/// File errors are rivulet-particles' [`FormatError`](rivulet_particles::FormatError): every
/// variant names the file.
pub use rivulet_particles::FormatError as VisionError;
