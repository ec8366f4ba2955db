//! Geometric primitives of the simulated town and their ray intersections.
//!
//! Every object is built from two shapes that cover a street scene well: boxes rotated about
//! the vertical axis only ([`YawBox`]: buildings, cars, sign plates, light housings, mast
//! arms) and vertical cylinders ([`Cylinder`]: poles, tree trunks). Rays are `origin + t *
//! direction`; the direction need not be unit length, `t` is then in units of its length.

use nalgebra::{Point3, Vector3};

/// Intersections closer than this (in ray parameter units) are ignored, so a ray that starts
/// on a surface does not hit that surface again.
pub const T_EPSILON: f64 = 1e-9;

/// Axis-aligned bounding box in world coordinates (meters).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };

    pub fn union(&self, other: &Aabb) -> Aabb {
        let mut out = *self;
        for k in 0..3 {
            out.min[k] = out.min[k].min(other.min[k]);
            out.max[k] = out.max[k].max(other.max[k]);
        }
        out
    }

    pub fn centroid(&self) -> [f64; 3] {
        [
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
            0.5 * (self.min[2] + self.max[2]),
        ]
    }

    /// Entry parameter of the ray into the box if it enters before `t_max`.
    ///
    /// `inv_dir` holds `1 / direction` per axis, finite (a zero component replaced by a
    /// tiny one, see `bvh::safe_inverse`), so plain comparisons never meet a NaN.
    #[inline]
    pub fn entry(&self, origin: &[f64; 3], inv_dir: &[f64; 3], t_max: f64) -> Option<f64> {
        let mut t0 = T_EPSILON;
        let mut t1 = t_max;
        for k in 0..3 {
            let a = (self.min[k] - origin[k]) * inv_dir[k];
            let b = (self.max[k] - origin[k]) * inv_dir[k];
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > t0 {
                t0 = near;
            }
            if far < t1 {
                t1 = far;
            }
        }
        (t0 <= t1).then_some(t0)
    }
}

/// A box rotated by `yaw` about the vertical axis: `|local x| <= half[0]`,
/// `|local y| <= half[1]`, `z0 <= z <= z1`, local axes rotated by `yaw` from world x, y.
/// Build it with [`YawBox::new`], which caches the yaw's cosine and sine.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct YawBox {
    pub center: [f64; 2],
    pub half: [f64; 2],
    pub yaw: f64,
    pub z0: f64,
    pub z1: f64,
    cos_yaw: f64,
    sin_yaw: f64,
}

impl YawBox {
    pub fn new(center: [f64; 2], half: [f64; 2], yaw: f64, z0: f64, z1: f64) -> Self {
        let (sin_yaw, cos_yaw) = yaw.sin_cos();
        YawBox {
            center,
            half,
            yaw,
            z0,
            z1,
            cos_yaw,
            sin_yaw,
        }
    }
}

/// A vertical cylinder of `radius` around `center` from `z0` to `z1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cylinder {
    pub center: [f64; 2],
    pub radius: f64,
    pub z0: f64,
    pub z1: f64,
}

/// Which face of a shape a ray hit: boxes 0..=5 are local +x, -x, +y, -y, +z, -z; cylinders
/// are 6 (side), 7 (top cap), 8 (bottom cap). The ground is 9.
pub type Face = u8;
pub const FACE_CYLINDER_SIDE: Face = 6;
pub const FACE_CYLINDER_TOP: Face = 7;
pub const FACE_CYLINDER_BOTTOM: Face = 8;
pub const FACE_GROUND: Face = 9;

/// A ray-shape intersection: parameter, outward unit normal (world), face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShapeHit {
    pub t: f64,
    pub normal: Vector3<f64>,
    pub face: Face,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    Box(YawBox),
    Cylinder(Cylinder),
}

impl Shape {
    pub fn bounds(&self) -> Aabb {
        match self {
            Shape::Box(b) => {
                let (s, c) = (b.sin_yaw, b.cos_yaw);
                let ex = (c * b.half[0]).abs() + (s * b.half[1]).abs();
                let ey = (s * b.half[0]).abs() + (c * b.half[1]).abs();
                Aabb {
                    min: [b.center[0] - ex, b.center[1] - ey, b.z0],
                    max: [b.center[0] + ex, b.center[1] + ey, b.z1],
                }
            }
            Shape::Cylinder(c) => Aabb {
                min: [c.center[0] - c.radius, c.center[1] - c.radius, c.z0],
                max: [c.center[0] + c.radius, c.center[1] + c.radius, c.z1],
            },
        }
    }

    /// The nearest intersection with `T_EPSILON < t < t_max`, if any.
    #[inline]
    pub fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_max: f64,
    ) -> Option<ShapeHit> {
        match self {
            Shape::Box(b) => intersect_box(b, origin, dir, t_max),
            Shape::Cylinder(c) => intersect_cylinder(c, origin, dir, t_max),
        }
    }
}

fn intersect_box(
    b: &YawBox,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    t_max: f64,
) -> Option<ShapeHit> {
    let (s, c) = (b.sin_yaw, b.cos_yaw);
    let px = origin.x - b.center[0];
    let py = origin.y - b.center[1];
    // world -> local is the rotation by -yaw
    let o = [c * px + s * py, -s * px + c * py, origin.z];
    let d = [c * dir.x + s * dir.y, -s * dir.x + c * dir.y, dir.z];
    let lo = [-b.half[0], -b.half[1], b.z0];
    let hi = [b.half[0], b.half[1], b.z1];
    let mut t_enter = f64::NEG_INFINITY;
    let mut t_exit = f64::INFINITY;
    let mut enter_face: Face = 0;
    for k in 0..3 {
        if d[k] == 0.0 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (t_lo, t_hi) = ((lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv);
        // entering through the low face means the ray travels towards +axis
        let (near, far, face) = if t_lo < t_hi {
            (t_lo, t_hi, 2 * k as Face + 1)
        } else {
            (t_hi, t_lo, 2 * k as Face)
        };
        if near > t_enter {
            t_enter = near;
            enter_face = face;
        }
        t_exit = t_exit.min(far);
    }
    if t_enter > t_exit || t_enter <= T_EPSILON || t_enter >= t_max {
        return None;
    }
    let axis = (enter_face / 2) as usize;
    let sign = if enter_face.is_multiple_of(2) {
        1.0
    } else {
        -1.0
    };
    let normal = match axis {
        0 => Vector3::new(c * sign, s * sign, 0.0),
        1 => Vector3::new(-s * sign, c * sign, 0.0),
        _ => Vector3::new(0.0, 0.0, sign),
    };
    Some(ShapeHit {
        t: t_enter,
        normal,
        face: enter_face,
    })
}

fn intersect_cylinder(
    cyl: &Cylinder,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    t_max: f64,
) -> Option<ShapeHit> {
    let ox = origin.x - cyl.center[0];
    let oy = origin.y - cyl.center[1];
    let r2 = cyl.radius * cyl.radius;
    let mut best: Option<ShapeHit> = None;
    let a = dir.x * dir.x + dir.y * dir.y;
    if a > 0.0 {
        let b = ox * dir.x + oy * dir.y;
        let cc = ox * ox + oy * oy - r2;
        let disc = b * b - a * cc;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            if t > T_EPSILON && t < t_max {
                let z = origin.z + t * dir.z;
                if z >= cyl.z0 && z <= cyl.z1 {
                    let nx = (ox + t * dir.x) / cyl.radius;
                    let ny = (oy + t * dir.y) / cyl.radius;
                    best = Some(ShapeHit {
                        t,
                        normal: Vector3::new(nx, ny, 0.0),
                        face: FACE_CYLINDER_SIDE,
                    });
                }
            }
        }
    }
    if dir.z != 0.0 {
        for (z, face, nz) in [
            (cyl.z1, FACE_CYLINDER_TOP, 1.0),
            (cyl.z0, FACE_CYLINDER_BOTTOM, -1.0),
        ] {
            // a cap is seen only from its outer side
            if (origin.z - z) * nz <= 0.0 {
                continue;
            }
            let t = (z - origin.z) / dir.z;
            let limit = best.map_or(t_max, |h| h.t);
            if t > T_EPSILON && t < limit {
                let x = ox + t * dir.x;
                let y = oy + t * dir.y;
                if x * x + y * y <= r2 {
                    best = Some(ShapeHit {
                        t,
                        normal: Vector3::new(0.0, 0.0, nz),
                        face,
                    });
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Shape {
        Shape::Box(YawBox::new([5.0, 0.0], [1.0, 2.0], 0.0, 0.0, 2.0))
    }

    #[test]
    fn box_hit_from_minus_x() {
        let hit = unit_box()
            .intersect(
                &Point3::new(0.0, 0.0, 1.0),
                &Vector3::new(1.0, 0.0, 0.0),
                100.0,
            )
            .unwrap();
        assert!((hit.t - 4.0).abs() < 1e-12);
        assert_eq!(hit.face, 1);
        assert!((hit.normal - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn rotated_box_normal_is_rotated() {
        let shape = Shape::Box(YawBox::new(
            [0.0, 5.0],
            [0.5, 0.5],
            std::f64::consts::FRAC_PI_2,
            0.0,
            1.0,
        ));
        let hit = shape
            .intersect(
                &Point3::new(0.0, 0.0, 0.5),
                &Vector3::new(0.0, 1.0, 0.0),
                100.0,
            )
            .unwrap();
        assert!((hit.t - 4.5).abs() < 1e-12);
        assert!((hit.normal - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        // local +x points along world +y, so the ray enters through the local -x face
        assert_eq!(hit.face, 1);
    }

    #[test]
    fn box_missed_above_and_beyond_t_max() {
        let b = unit_box();
        let o = Point3::new(0.0, 0.0, 3.0);
        assert!(b
            .intersect(&o, &Vector3::new(1.0, 0.0, 0.0), 100.0)
            .is_none());
        let o = Point3::new(0.0, 0.0, 1.0);
        assert!(b.intersect(&o, &Vector3::new(1.0, 0.0, 0.0), 3.9).is_none());
    }

    #[test]
    fn cylinder_side_and_cap() {
        let c = Shape::Cylinder(Cylinder {
            center: [3.0, 0.0],
            radius: 0.5,
            z0: 0.0,
            z1: 2.0,
        });
        let side = c
            .intersect(
                &Point3::new(0.0, 0.0, 1.0),
                &Vector3::new(2.0, 0.0, 0.0),
                100.0,
            )
            .unwrap();
        assert!((side.t - 1.25).abs() < 1e-12);
        assert_eq!(side.face, FACE_CYLINDER_SIDE);
        let top = c
            .intersect(
                &Point3::new(3.0, 0.1, 5.0),
                &Vector3::new(0.0, 0.0, -1.0),
                100.0,
            )
            .unwrap();
        assert!((top.t - 3.0).abs() < 1e-12);
        assert_eq!(top.face, FACE_CYLINDER_TOP);
    }

    #[test]
    fn aabb_of_rotated_box_contains_corners() {
        let s = Shape::Box(YawBox::new([1.0, 1.0], [2.0, 0.5], 0.3, 0.0, 1.0));
        let bb = s.bounds();
        let (sn, cs) = 0.3_f64.sin_cos();
        for (lx, ly) in [(2.0, 0.5), (-2.0, 0.5), (2.0, -0.5), (-2.0, -0.5)] {
            let x = 1.0 + cs * lx - sn * ly;
            let y = 1.0 + sn * lx + cs * ly;
            assert!(x >= bb.min[0] - 1e-12 && x <= bb.max[0] + 1e-12);
            assert!(y >= bb.min[1] - 1e-12 && y <= bb.max[1] + 1e-12);
        }
    }
}
