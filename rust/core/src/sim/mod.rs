//! Ray-casting simulation of a static town (the built-in synthetic drive).
//!
//! - [`shapes`]: yaw-rotated boxes and vertical cylinders with exact ray intersections.
//! - [`bvh`]: a bounding volume hierarchy over them.
//! - [`scene`]: flat ground (z = 0) with a BEV material raster, plus the primitives.
//! - [`sensors`]: spinning LiDAR, pinhole camera and plain ray batches, parallel with rayon.
//! - [`shading`]: the RGB image of a camera render.
//! - [`evidence`]: per-pixel kernels of the simulated evidential perception.
//!
//! The world's layout and the noise models' parameters live in Python (`uplam.simulation`);
//! this module does the per-ray and per-pixel work, deterministically.

pub mod bvh;
pub mod evidence;
pub mod scene;
pub mod sensors;
pub mod shading;
pub mod shapes;

pub use scene::{GroundRaster, Primitive, Scene, SceneHit, Surface};
pub use sensors::{
    cast_rays, lidar_scan, render_camera, HitRecord, LidarSpec, PinholeSpec, MATERIAL_NONE,
};
pub use shapes::{Aabb, Cylinder, Shape, YawBox};
