//! Simulated sensors: a spinning multi-beam LiDAR, a pinhole camera and plain ray batches,
//! all cast against a [`Scene`] in parallel (rayon). Results are exact, noise-free hits;
//! noise models live in the caller (`uplam.simulation`), seeded there.

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use crate::error::{CoreError, Result};
use crate::sim::scene::{Scene, SceneHit, Surface};
use crate::sim::shapes::Face;

/// Material code reported where a ray hits nothing (sky, beyond range).
pub const MATERIAL_NONE: u8 = 255;
/// Rays per rayon work item; small batches balance well, large ones amortize scheduling.
const MIN_RAYS_PER_TASK: usize = 512;
/// Most rays one LiDAR revolution or one image may cast (8192 x 8192 pixels).
pub const MAX_RAYS: usize = 1 << 26;

fn check_ray_count(name: &'static str, a: usize, b: usize) -> Result<usize> {
    a.checked_mul(b).filter(|&n| n <= MAX_RAYS).ok_or_else(|| {
        CoreError::invalid(
            name,
            format!("{a} x {b} rays exceed the limit of {MAX_RAYS}"),
        )
    })
}

/// One ray's result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HitRecord {
    /// Ray parameter of the hit (meters for unit directions), `f64::INFINITY` for none.
    pub t: f64,
    pub material: u8,
    /// Object index of the primitive hit, -1 for the ground or nothing.
    pub object: i32,
    /// Ground-truth instance id, 0 = none.
    pub instance: i32,
    pub face: Face,
    /// |cos| of the angle between the ray and the surface normal, 0 for none.
    pub cos_incidence: f32,
    /// Outward unit normal (world), zero for none.
    pub normal: [f32; 3],
    /// Hit point (world), NaN for none.
    pub point: [f32; 3],
}

impl HitRecord {
    pub const NONE: HitRecord = HitRecord {
        t: f64::INFINITY,
        material: MATERIAL_NONE,
        object: -1,
        instance: 0,
        face: u8::MAX,
        cos_incidence: 0.0,
        normal: [0.0; 3],
        point: [f32::NAN; 3],
    };

    fn from_hit(scene: &Scene, origin: &Point3<f64>, dir: &Vector3<f64>, hit: &SceneHit) -> Self {
        let p = origin + dir * hit.t;
        let (material, object, instance) = match hit.surface {
            Surface::Ground => (scene.ground().material_at(p.x, p.y), -1, 0),
            Surface::Primitive(i) => {
                let prim = &scene.primitives()[i as usize];
                (prim.material, prim.object, prim.instance)
            }
        };
        let cos_incidence = (dir.dot(&hit.normal).abs() / dir.norm()) as f32;
        HitRecord {
            t: hit.t,
            material,
            object,
            instance,
            face: hit.face,
            cos_incidence,
            normal: [
                hit.normal.x as f32,
                hit.normal.y as f32,
                hit.normal.z as f32,
            ],
            point: [p.x as f32, p.y as f32, p.z as f32],
        }
    }
}

fn cast_one(scene: &Scene, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> HitRecord {
    match scene.cast(origin, dir, t_max) {
        Some(hit) => HitRecord::from_hit(scene, origin, dir, &hit),
        None => HitRecord::NONE,
    }
}

/// A spinning LiDAR: one ray per (beam elevation, azimuth step).
#[derive(Clone, Debug, PartialEq)]
pub struct LidarSpec {
    /// Beam elevations, radians (positive up), in the LiDAR frame.
    pub elevations: Vec<f64>,
    /// Azimuth steps per revolution; step `a` looks at azimuth `2 pi a / steps`,
    /// counter-clockwise from the LiDAR's +x axis.
    pub azimuth_steps: usize,
    pub min_range: f64,
    pub max_range: f64,
}

impl LidarSpec {
    fn validate(&self) -> Result<()> {
        if self.elevations.is_empty() || self.elevations.iter().any(|e| !e.is_finite()) {
            return Err(CoreError::invalid(
                "elevations",
                "need at least one finite beam elevation (radians)",
            ));
        }
        if self.azimuth_steps == 0 {
            return Err(CoreError::invalid("azimuth_steps", "must be > 0"));
        }
        check_ray_count("azimuth_steps", self.elevations.len(), self.azimuth_steps)?;
        if !(self.min_range.is_finite()
            && self.max_range.is_finite()
            && 0.0 <= self.min_range
            && self.min_range < self.max_range)
        {
            return Err(CoreError::invalid(
                "max_range",
                format!(
                    "need 0 <= min_range < max_range (finite meters), got {} and {}",
                    self.min_range, self.max_range
                ),
            ));
        }
        Ok(())
    }

    /// Unit direction of ray `index` (beam-major: `beam * azimuth_steps + step`), LiDAR frame.
    pub fn direction(&self, index: usize) -> Vector3<f64> {
        let beam = index / self.azimuth_steps;
        let step = index % self.azimuth_steps;
        let az = std::f64::consts::TAU * step as f64 / self.azimuth_steps as f64;
        let (se, ce) = self.elevations[beam].sin_cos();
        let (sa, ca) = az.sin_cos();
        Vector3::new(ce * ca, ce * sa, se)
    }
}

/// One LiDAR revolution from `pose_world_lidar`. Returns `beams * azimuth_steps` records,
/// beam-major; `t` is the range in meters. Hits closer than `min_range` or beyond
/// `max_range` are reported as none (the sensor gives no return).
pub fn lidar_scan(
    scene: &Scene,
    pose_world_lidar: &Isometry3<f64>,
    spec: &LidarSpec,
) -> Result<Vec<HitRecord>> {
    spec.validate()?;
    let n = spec.elevations.len() * spec.azimuth_steps;
    let origin = Point3::from(pose_world_lidar.translation.vector);
    let rot = pose_world_lidar.rotation;
    // sin/cos tables: a direction is then three products (as LidarSpec::direction)
    let beams: Vec<(f64, f64)> = spec.elevations.iter().map(|e| e.sin_cos()).collect();
    let steps: Vec<(f64, f64)> = (0..spec.azimuth_steps)
        .map(|a| (std::f64::consts::TAU * a as f64 / spec.azimuth_steps as f64).sin_cos())
        .collect();
    Ok((0..n)
        .into_par_iter()
        .with_min_len(MIN_RAYS_PER_TASK)
        .map(|i| {
            let (se, ce) = beams[i / spec.azimuth_steps];
            let (sa, ca) = steps[i % spec.azimuth_steps];
            let dir = rot * Vector3::new(ce * ca, ce * sa, se);
            let rec = cast_one(scene, &origin, &dir, spec.max_range);
            if rec.t < spec.min_range {
                HitRecord::NONE
            } else {
                rec
            }
        })
        .collect())
}

/// A pinhole camera (OpenCV frame: x right, y down, z forward).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeSpec {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
    /// Depth along the optical axis beyond which nothing is seen, meters.
    pub max_depth: f64,
}

impl PinholeSpec {
    fn validate(&self) -> Result<()> {
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(CoreError::invalid(
                "intrinsics",
                "focal lengths must be finite and > 0, principal point finite",
            ));
        }
        if self.width == 0 || self.height == 0 {
            return Err(CoreError::invalid(
                "image size",
                "width and height must be > 0",
            ));
        }
        check_ray_count("image size", self.width, self.height)?;
        if !(self.max_depth.is_finite() && self.max_depth > 0.0) {
            return Err(CoreError::invalid(
                "max_depth",
                "must be finite and > 0 meters",
            ));
        }
        Ok(())
    }
}

/// Render one image: the ray through each pixel center `(u + 0.5, v + 0.5)`, row-major
/// `(height, width)`. The ray direction has unit depth, so `t` is the depth along the
/// optical axis (meters); the closest hit per pixel is exactly what a depth buffer keeps.
pub fn render_camera(
    scene: &Scene,
    pose_world_camera: &Isometry3<f64>,
    spec: &PinholeSpec,
) -> Result<Vec<HitRecord>> {
    spec.validate()?;
    let origin = Point3::from(pose_world_camera.translation.vector);
    let rot = pose_world_camera.rotation;
    let n = spec.width * spec.height;
    Ok((0..n)
        .into_par_iter()
        .with_min_len(MIN_RAYS_PER_TASK)
        .map(|i| {
            let (v, u) = (i / spec.width, i % spec.width);
            let d_cam = Vector3::new(
                (u as f64 + 0.5 - spec.cx) / spec.fx,
                (v as f64 + 0.5 - spec.cy) / spec.fy,
                1.0,
            );
            cast_one(scene, &origin, &(rot * d_cam), spec.max_depth)
        })
        .collect())
}

/// Cast arbitrary rays: `origins` and `dirs` flat `(N, 3)` world buffers; `t_max` per ray
/// or one value for all (slice of length 1).
pub fn cast_rays(
    scene: &Scene,
    origins: &[f64],
    dirs: &[f64],
    t_max: &[f64],
) -> Result<Vec<HitRecord>> {
    if !origins.len().is_multiple_of(3) {
        return Err(CoreError::shape(
            "origins",
            "(N, 3)",
            format!("flat length {}", origins.len()),
        ));
    }
    let n = origins.len() / 3;
    if dirs.len() != origins.len() {
        return Err(CoreError::shape(
            "dirs",
            format!("({n}, 3)"),
            format!("flat length {}", dirs.len()),
        ));
    }
    if t_max.len() != 1 && t_max.len() != n {
        return Err(CoreError::shape(
            "t_max",
            format!("(1,) or ({n},)"),
            format!("length {}", t_max.len()),
        ));
    }
    for (name, values) in [("origins", origins), ("dirs", dirs)] {
        if values.iter().any(|v| !v.is_finite()) {
            return Err(CoreError::invalid(name, "must be finite"));
        }
    }
    if t_max.iter().any(|t| t.is_nan()) {
        return Err(CoreError::invalid(
            "t_max",
            "must not be NaN (+inf is allowed)",
        ));
    }
    Ok((0..n)
        .into_par_iter()
        .with_min_len(MIN_RAYS_PER_TASK)
        .map(|i| {
            let o = Point3::new(origins[3 * i], origins[3 * i + 1], origins[3 * i + 2]);
            let d = Vector3::new(dirs[3 * i], dirs[3 * i + 1], dirs[3 * i + 2]);
            let limit = if t_max.len() == 1 { t_max[0] } else { t_max[i] };
            if d.norm_squared() == 0.0 {
                HitRecord::NONE
            } else {
                cast_one(scene, &o, &d, limit)
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::{GroundRaster, Primitive};
    use crate::sim::shapes::{Shape, YawBox};
    use nalgebra::{Translation3, UnitQuaternion};

    fn wall_scene() -> Scene {
        let ground = GroundRaster::new(-100, -100, 200, 200, 1.0, vec![3; 40_000], 4).unwrap();
        let wall = Primitive {
            shape: Shape::Box(YawBox::new([10.0, 0.0], [0.5, 50.0], 0.0, 0.0, 5.0)),
            material: 20,
            object: 0,
            instance: 3,
        };
        Scene::new(vec![wall], ground).unwrap()
    }

    #[test]
    fn lidar_sees_wall_ahead_and_ground_behind() {
        let scene = wall_scene();
        let pose =
            Isometry3::from_parts(Translation3::new(0.0, 0.0, 2.0), UnitQuaternion::identity());
        let spec = LidarSpec {
            elevations: vec![0.0, -0.3],
            azimuth_steps: 4,
            min_range: 0.5,
            max_range: 100.0,
        };
        let recs = lidar_scan(&scene, &pose, &spec).unwrap();
        assert_eq!(recs.len(), 8);
        // beam 0, azimuth 0: horizontal, straight at the wall 9.5 m away
        assert!((recs[0].t - 9.5).abs() < 1e-9);
        assert_eq!(recs[0].instance, 3);
        // beam 0, azimuth pi: horizontal backwards, nothing
        assert!(recs[2].t.is_infinite());
        // beam 1, azimuth pi: down to the ground at 2 / sin(0.3)
        assert!((recs[6].t - 2.0 / 0.3_f64.sin()).abs() < 1e-9);
        assert_eq!(recs[6].material, 3);
        // the ray order and directions are those of LidarSpec::direction
        let d = spec.direction(6);
        assert!((recs[6].t - 2.0 / -d.z).abs() < 1e-9 && (d.x + 0.3_f64.cos()).abs() < 1e-12);
    }

    #[test]
    fn camera_depth_is_along_the_axis() {
        let scene = wall_scene();
        // camera looking along world +x: camera z = world x, camera x = world -y, y = -z
        let rot = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 2.0),
            UnitQuaternion::from_rotation_matrix(&rot),
        );
        let spec = PinholeSpec {
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 10.0,
            width: 100,
            height: 20,
            max_depth: 50.0,
        };
        let recs = render_camera(&scene, &pose, &spec).unwrap();
        for rec in &recs {
            assert!((rec.t - 9.5).abs() < 1e-9, "depth {}", rec.t);
        }
        assert!(lidar_scan(
            &scene,
            &pose,
            &LidarSpec {
                elevations: vec![],
                azimuth_steps: 1,
                min_range: 0.0,
                max_range: 1.0
            }
        )
        .is_err());
    }

    #[test]
    fn ray_batch_checks_lengths() {
        let scene = wall_scene();
        let recs = cast_rays(&scene, &[0.0, 0.0, 1.0], &[1.0, 0.0, 0.0], &[f64::INFINITY]).unwrap();
        assert!((recs[0].t - 9.5).abs() < 1e-12);
        assert!(cast_rays(&scene, &[0.0, 0.0], &[1.0, 0.0], &[1.0]).is_err());
        assert!(cast_rays(&scene, &[0.0, 0.0, 1.0], &[1.0, 0.0, 0.0], &[1.0, 2.0]).is_err());
    }
}
