//! RGB rendering of a camera render (`uplam.simulation.camera`): base colours, lamps of
//! traffic lights, Lambert shading, world-anchored texture, haze, sky, exposure and sensor
//! noise. Deterministic: the noise of pixel i comes from a counter-based generator
//! (SplitMix64 of `seed` and i), so the image does not depend on the thread split.

use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// Material code of "nothing hit" (sky).
pub const MATERIAL_SKY: u8 = 255;

/// Per-pixel inputs: the arrays a camera render returns, flat row-major `(h, w)` or `(h, w, 3)`.
#[derive(Clone, Copy, Debug)]
pub struct RenderView<'a> {
    pub h: usize,
    pub w: usize,
    pub material: &'a [u8],
    pub object: &'a [i32],
    pub face: &'a [u8],
    pub instance: &'a [i32],
    pub normal: &'a [f32],
    pub point: &'a [f32],
    pub depth: &'a [f64],
}

/// How a render becomes an image (see `uplam.simulation.camera`).
#[derive(Clone, Debug)]
pub struct Shading<'a> {
    /// (256 * 3) base colour per material, 0..255.
    pub material_colors: &'a [f32],
    /// (n_objects * 3) base colour per object (used when object >= 0).
    pub object_colors: &'a [f32],
    /// Sign plates: faces other than local +x (0) show this colour (the back and edges).
    pub sign_material: u8,
    pub sign_back_color: [f32; 3],
    /// Light heads: three lamps on the front face (local +x).
    pub light_material: u8,
    /// (n_ids * 7) landmark boxes by id: cx, cy, half_depth, half_width, yaw, z0, z1.
    pub landmark_boxes: &'a [f64],
    /// Lit lamp of landmark `id`: `(phase + id) % 3`, lamps top (0) to bottom (2).
    pub lamp_phase: i64,
    pub lamp_radius: f32,
    pub lamp_heights: [f32; 3],
    pub lamp_colors: [[f32; 3]; 3],
    pub lamp_dim: f32,
    pub sun: [f32; 3],
    pub ambient: f32,
    pub diffuse: f32,
    /// (voxel size m, amplitude, salt) of two value-noise textures.
    pub textures: [(f32, f32, u64); 2],
    pub haze_distance: f32,
    pub sky_color: [f32; 3],
    /// Sky brightness factor at the top and bottom image rows.
    pub sky_gradient: (f32, f32),
    /// Per-channel exposure gain (auto exposure x white balance).
    pub exposure: [f32; 3],
    pub pixel_noise: f32,
    pub noise_seed: u64,
}

#[inline]
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in (0, 1].
#[inline]
fn unit(bits: u64) -> f64 {
    ((bits >> 11) as f64 + 1.0) / (1u64 << 53) as f64
}

/// Value in [-1, 1] per integer voxel.
#[inline]
fn voxel_value(ix: i64, iy: i64, iz: i64, salt: u64) -> f32 {
    let h = splitmix64(
        (ix as u64).wrapping_mul(0x9E37_79B1)
            ^ (iy as u64).wrapping_mul(0x85EB_CA77).rotate_left(21)
            ^ (iz as u64).wrapping_mul(0xC2B2_AE3D).rotate_left(42)
            ^ salt,
    );
    (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

impl Shading<'_> {
    fn lamp_color(&self, view: &RenderView<'_>, p: usize, base: [f32; 3]) -> [f32; 3] {
        let id = view.instance[p];
        let n_ids = self.landmark_boxes.len() / 7;
        if id <= 0 || id as usize >= n_ids {
            return base;
        }
        let b = &self.landmark_boxes[id as usize * 7..id as usize * 7 + 7];
        let (px, py, pz) = (
            view.point[3 * p] as f64,
            view.point[3 * p + 1] as f64,
            view.point[3 * p + 2] as f64,
        );
        let (s, c) = b[4].sin_cos();
        let lateral = -(px - b[0]) * s + (py - b[1]) * c;
        let height = b[6] - b[5];
        let rel = (pz - b[5]) / height;
        let lit = (self.lamp_phase + id as i64).rem_euclid(3) as usize;
        for (k, lamp_h) in self.lamp_heights.iter().enumerate() {
            let dz = (rel - *lamp_h as f64) * height;
            if lateral * lateral + dz * dz <= (self.lamp_radius as f64).powi(2) {
                let f = if k == lit { 1.0 } else { self.lamp_dim };
                let col = self.lamp_colors[k];
                return [col[0] * f, col[1] * f, col[2] * f];
            }
        }
        base
    }

    fn pixel(&self, view: &RenderView<'_>, y: usize, x: usize) -> [f32; 3] {
        let p = y * view.w + x;
        let t = if view.h > 1 {
            y as f32 / (view.h - 1) as f32
        } else {
            0.0
        };
        let grad = self.sky_gradient.0 + (self.sky_gradient.1 - self.sky_gradient.0) * t;
        let sky = [
            self.sky_color[0] * grad,
            self.sky_color[1] * grad,
            self.sky_color[2] * grad,
        ];
        let mat = view.material[p];
        if mat == MATERIAL_SKY {
            return sky;
        }
        let obj = view.object[p];
        let n_obj = self.object_colors.len() / 3;
        let mut base = if obj >= 0 && (obj as usize) < n_obj {
            let o = obj as usize * 3;
            [
                self.object_colors[o],
                self.object_colors[o + 1],
                self.object_colors[o + 2],
            ]
        } else {
            let m = mat as usize * 3;
            [
                self.material_colors[m],
                self.material_colors[m + 1],
                self.material_colors[m + 2],
            ]
        };
        let face = view.face[p];
        if mat == self.sign_material && face != 0 {
            base = self.sign_back_color;
        } else if mat == self.light_material && face == 0 {
            base = self.lamp_color(view, p, base);
        }
        let n = &view.normal[3 * p..3 * p + 3];
        let lambert = (n[0] * self.sun[0] + n[1] * self.sun[1] + n[2] * self.sun[2]).max(0.0);
        let mut light = self.ambient + self.diffuse * lambert;
        let pt = &view.point[3 * p..3 * p + 3];
        let mut texture = 1.0;
        for (size, amplitude, salt) in self.textures {
            let cell = |v: f32| (v / size).floor() as i64;
            texture += amplitude * voxel_value(cell(pt[0]), cell(pt[1]), cell(pt[2]), salt);
        }
        light *= texture;
        let haze = (-(view.depth[p] as f32) / self.haze_distance).exp();
        let mut out = [0.0; 3];
        for ch in 0..3 {
            out[ch] = base[ch] * light * haze + sky[ch] * (1.0 - haze);
        }
        out
    }
}

/// `(h, w, 3)` uint8 RGB image of a render.
pub fn shade_rgb(view: &RenderView<'_>, shading: &Shading<'_>) -> Result<Vec<u8>> {
    let n = view.h * view.w;
    let lens = [
        ("material", view.material.len(), n),
        ("object", view.object.len(), n),
        ("face", view.face.len(), n),
        ("instance", view.instance.len(), n),
        ("normal", view.normal.len(), 3 * n),
        ("point", view.point.len(), 3 * n),
        ("depth", view.depth.len(), n),
        ("material_colors", shading.material_colors.len(), 256 * 3),
    ];
    for (name, got, want) in lens {
        if got != want {
            return Err(CoreError::shape(
                name,
                format!("{want} values"),
                format!("{got} values"),
            ));
        }
    }
    if !shading.object_colors.len().is_multiple_of(3)
        || !shading.landmark_boxes.len().is_multiple_of(7)
    {
        return Err(CoreError::invalid(
            "object_colors",
            "object colours need 3 values each, landmark boxes 7",
        ));
    }
    let positive = |v: f32| v.is_finite() && v > 0.0;
    if !positive(shading.haze_distance) || shading.textures.iter().any(|t| !positive(t.0)) {
        return Err(CoreError::invalid(
            "haze_distance",
            "haze distance and texture voxel sizes must be > 0",
        ));
    }
    let mut out = vec![0_u8; 3 * n];
    if n == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(3 * view.w)
        .enumerate()
        .for_each(|(y, row)| {
            for x in 0..view.w {
                let c = shading.pixel(view, y, x);
                let p = (y * view.w + x) as u64;
                // three Gaussian values per pixel (Box-Muller on counter-based uniforms)
                let r1 =
                    splitmix64(shading.noise_seed ^ (2 * p).wrapping_mul(0xD1B5_4A32_D192_ED03));
                let r2 = splitmix64(r1);
                let r3 = splitmix64(r2);
                let r4 = splitmix64(r3);
                let (a, b) = (unit(r1), std::f64::consts::TAU * unit(r2));
                let (c2, d2) = (unit(r3), std::f64::consts::TAU * unit(r4));
                let g = [
                    (-2.0 * a.ln()).sqrt() * b.cos(),
                    (-2.0 * a.ln()).sqrt() * b.sin(),
                    (-2.0 * c2.ln()).sqrt() * d2.cos(),
                ];
                for ch in 0..3 {
                    let v = c[ch] * shading.exposure[ch] + shading.pixel_noise * g[ch] as f32;
                    row[3 * x + ch] = v.round_ties_even().clamp(0.0, 255.0) as u8;
                }
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sky_and_ground_and_noise() {
        let (h, w) = (2, 2);
        let material = [255, 255, 0, 0];
        let object = [-1; 4];
        let face = [0; 4];
        let instance = [0; 4];
        let normal = [0.0, 0.0, 1.0].repeat(4);
        let point = [1.0_f32, 2.0, 0.0].repeat(4);
        let depth = [f64::INFINITY, f64::INFINITY, 5.0, 5.0];
        let view = RenderView {
            h,
            w,
            material: &material,
            object: &object,
            face: &face,
            instance: &instance,
            normal: &normal,
            point: &point,
            depth: &depth,
        };
        let mut colors = vec![0.0_f32; 256 * 3];
        colors[..3].copy_from_slice(&[100.0, 100.0, 100.0]);
        let shading = Shading {
            material_colors: &colors,
            object_colors: &[],
            sign_material: 10,
            sign_back_color: [150.0; 3],
            light_material: 11,
            landmark_boxes: &[],
            lamp_phase: 0,
            lamp_radius: 0.09,
            lamp_heights: [0.82, 0.5, 0.18],
            lamp_colors: [[255.0, 0.0, 0.0]; 3],
            lamp_dim: 0.25,
            sun: [0.0, 0.0, 1.0],
            ambient: 0.55,
            diffuse: 0.45,
            textures: [(0.1, 0.0, 1), (0.5, 0.0, 2)],
            haze_distance: 1e9,
            sky_color: [150.0, 185.0, 225.0],
            sky_gradient: (1.0, 1.0),
            exposure: [1.0; 3],
            pixel_noise: 0.0,
            noise_seed: 7,
        };
        let img = shade_rgb(&view, &shading).unwrap();
        assert_eq!(&img[..3], &[150, 185, 225]);
        assert_eq!(&img[6..9], &[100, 100, 100]);
        let noisy = Shading {
            pixel_noise: 3.0,
            ..shading.clone()
        };
        let a = shade_rgb(&view, &noisy).unwrap();
        assert_eq!(a, shade_rgb(&view, &noisy).unwrap());
        assert_ne!(a, img);
        let bad = RenderView {
            depth: &depth[..3],
            ..view
        };
        assert!(shade_rgb(&bad, &shading).is_err());
    }
}
