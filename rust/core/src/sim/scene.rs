//! The static scene a simulated sensor sees: a flat ground plane (z = 0) whose surface
//! material comes from a BEV raster, plus primitives (boxes, cylinders) with a material, an
//! object index and a ground-truth instance id.

use nalgebra::{Point3, Vector3};

use crate::error::{CoreError, Result};
use crate::geometry::{cell_index, check_resolution};
use crate::sim::bvh::Bvh;
use crate::sim::shapes::{Face, Shape, FACE_GROUND};

/// One solid of the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    /// Surface material code (meaning defined by the caller, e.g. `uplam.simulation`).
    pub material: u8,
    /// Index of the object this primitive belongs to (>= 0), e.g. one building.
    pub object: i32,
    /// Ground-truth instance id (landmark id), 0 = none.
    pub instance: i32,
}

/// Surface materials of the ground plane on a BEV grid (`floor(coordinate / resolution)`).
#[derive(Clone, Debug)]
pub struct GroundRaster {
    pub ix0: i64,
    pub iy0: i64,
    pub nx: usize,
    pub ny: usize,
    pub resolution: f64,
    /// Row-major `(ny, nx)`: row = iy - iy0, column = ix - ix0.
    pub materials: Vec<u8>,
    /// Material of the ground outside the raster.
    pub outside: u8,
}

impl GroundRaster {
    pub fn new(
        ix0: i64,
        iy0: i64,
        nx: usize,
        ny: usize,
        resolution: f64,
        materials: Vec<u8>,
        outside: u8,
    ) -> Result<Self> {
        check_resolution(resolution)?;
        if nx.checked_mul(ny) != Some(materials.len()) {
            return Err(CoreError::shape(
                "ground_materials",
                format!("({ny}, {nx})"),
                format!("{} values", materials.len()),
            ));
        }
        Ok(GroundRaster {
            ix0,
            iy0,
            nx,
            ny,
            resolution,
            materials,
            outside,
        })
    }

    /// Material at world (x, y), meters.
    #[inline]
    pub fn material_at(&self, x: f64, y: f64) -> u8 {
        let (Some(ix), Some(iy)) = (
            cell_index(x, self.resolution),
            cell_index(y, self.resolution),
        ) else {
            return self.outside;
        };
        let (Some(col), Some(row)) = (ix.checked_sub(self.ix0), iy.checked_sub(self.iy0)) else {
            return self.outside;
        };
        if col < 0 || row < 0 || col >= self.nx as i64 || row >= self.ny as i64 {
            return self.outside;
        }
        self.materials[row as usize * self.nx + col as usize]
    }
}

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Surface {
    Ground,
    Primitive(u32),
}

/// The closest intersection of a ray with the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneHit {
    pub t: f64,
    pub surface: Surface,
    /// Outward unit normal in the world frame.
    pub normal: Vector3<f64>,
    pub face: Face,
}

/// Ground plane + primitives with a BVH.
#[derive(Clone, Debug)]
pub struct Scene {
    primitives: Vec<Primitive>,
    bvh: Bvh,
    ground: GroundRaster,
    /// Top of the highest primitive (or 0): rays above it and rising hit nothing.
    z_top: f64,
}

impl Scene {
    /// Check every primitive (finite, positive extents) and build the BVH.
    pub fn new(primitives: Vec<Primitive>, ground: GroundRaster) -> Result<Self> {
        for p in &primitives {
            validate_shape(&p.shape)?;
            if p.instance < 0 || p.object < 0 {
                return Err(CoreError::invalid(
                    "primitives",
                    format!(
                        "object and instance ids must be >= 0, got object {} instance {}",
                        p.object, p.instance
                    ),
                ));
            }
        }
        let bounds: Vec<_> = primitives.iter().map(|p| p.shape.bounds()).collect();
        let bvh = Bvh::build(&bounds);
        let z_top = bounds.iter().map(|b| b.max[2]).fold(0.0, f64::max);
        Ok(Scene {
            primitives,
            bvh,
            ground,
            z_top,
        })
    }

    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    pub fn ground(&self) -> &GroundRaster {
        &self.ground
    }

    /// Closest hit of `origin + t * dir` with `0 < t < t_max`, ground included.
    ///
    /// The ground is the plane z = 0, seen from above only.
    pub fn cast(&self, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<SceneHit> {
        let mut limit = t_max;
        if dir.z > 0.0 {
            // a rising ray leaves the scene's height band: this prunes sky rays early
            let t_top = (self.z_top - origin.z) / dir.z;
            if t_top <= 0.0 {
                return None;
            }
            limit = limit.min(t_top);
        }
        let mut best = None;
        if dir.z < 0.0 && origin.z > 0.0 {
            let t = -origin.z / dir.z;
            if t < limit {
                limit = t;
                best = Some(SceneHit {
                    t,
                    surface: Surface::Ground,
                    normal: Vector3::new(0.0, 0.0, 1.0),
                    face: FACE_GROUND,
                });
            }
        }
        let o = [origin.x, origin.y, origin.z];
        let d = [dir.x, dir.y, dir.z];
        let mut closest = None;
        let found = self.bvh.closest(&o, &d, limit, |i, lim| {
            let hit = self.primitives[i as usize]
                .shape
                .intersect(origin, dir, lim)?;
            closest = Some(hit);
            Some(hit.t)
        });
        // `closest` holds the last accepted hit, which is the closest: the BVH only accepts
        // hits below the shrinking limit.
        if let (Some((t, index)), Some(hit)) = (found, closest) {
            best = Some(SceneHit {
                t,
                surface: Surface::Primitive(index),
                normal: hit.normal,
                face: hit.face,
            });
        }
        best
    }
}

fn validate_shape(shape: &Shape) -> Result<()> {
    let ok = match shape {
        Shape::Box(b) => {
            let vals = [
                b.center[0],
                b.center[1],
                b.half[0],
                b.half[1],
                b.yaw,
                b.z0,
                b.z1,
            ];
            vals.iter().all(|v| v.is_finite()) && b.half[0] > 0.0 && b.half[1] > 0.0 && b.z1 > b.z0
        }
        Shape::Cylinder(c) => {
            let vals = [c.center[0], c.center[1], c.radius, c.z0, c.z1];
            vals.iter().all(|v| v.is_finite()) && c.radius > 0.0 && c.z1 > c.z0
        }
    };
    if ok {
        Ok(())
    } else {
        Err(CoreError::invalid(
            "primitives",
            format!("every value must be finite, extents > 0 and z1 > z0; got {shape:?}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::shapes::{Cylinder, YawBox};

    fn scene() -> Scene {
        let ground = GroundRaster::new(
            -10,
            -10,
            20,
            20,
            1.0,
            (0..400).map(|i| (i % 7) as u8).collect(),
            99,
        )
        .unwrap();
        let prims = vec![
            Primitive {
                shape: Shape::Box(YawBox::new([5.0, 0.0], [0.5, 0.5], 0.0, 0.0, 3.0)),
                material: 10,
                object: 0,
                instance: 0,
            },
            Primitive {
                shape: Shape::Cylinder(Cylinder {
                    center: [3.0, 0.0],
                    radius: 0.1,
                    z0: 0.0,
                    z1: 1.0,
                }),
                material: 11,
                object: 1,
                instance: 7,
            },
        ];
        Scene::new(prims, ground).unwrap()
    }

    #[test]
    fn nearest_of_pole_box_and_ground() {
        let s = scene();
        let o = Point3::new(0.0, 0.0, 2.0);
        // above the pole: the box
        let hit = s.cast(&o, &Vector3::new(1.0, 0.0, 0.0), 100.0).unwrap();
        assert_eq!(hit.surface, Surface::Primitive(0));
        assert!((hit.t - 4.5).abs() < 1e-12);
        // down at the pole
        let d = Vector3::new(3.0, 0.0, -1.5);
        let hit = s.cast(&o, &d, 100.0).unwrap();
        assert_eq!(hit.surface, Surface::Primitive(1));
        // steeply down: the ground
        let hit = s.cast(&o, &Vector3::new(1.0, 0.0, -2.0), 100.0).unwrap();
        assert_eq!(hit.surface, Surface::Ground);
        assert!((hit.t - 1.0).abs() < 1e-12);
        assert_eq!(s.ground().material_at(1.0, 0.0), ((10 * 20 + 11) % 7) as u8);
        assert_eq!(s.ground().material_at(100.0, 0.0), 99);
        // up into the sky: nothing
        assert!(s.cast(&o, &Vector3::new(0.0, 0.0, 1.0), 100.0).is_none());
    }

    #[test]
    fn bad_primitives_are_rejected() {
        let ground = GroundRaster::new(0, 0, 1, 1, 0.1, vec![0], 0).unwrap();
        let bad = Primitive {
            shape: Shape::Cylinder(Cylinder {
                center: [0.0, f64::NAN],
                radius: 0.1,
                z0: 0.0,
                z1: 1.0,
            }),
            material: 0,
            object: 0,
            instance: 0,
        };
        assert!(Scene::new(vec![bad], ground.clone()).is_err());
        assert!(GroundRaster::new(0, 0, 2, 2, 0.1, vec![0; 3], 0).is_err());
    }
}
