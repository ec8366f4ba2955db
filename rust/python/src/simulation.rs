//! Bindings of `uplam_core::sim`: the ray-cast scene of the synthetic drive.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use uplam_core::sim::evidence::{self, CoarseField, LogitModel};
use uplam_core::sim::shading::{self, RenderView, Shading};
use uplam_core::sim::{
    cast_rays, lidar_scan, render_camera, Cylinder, GroundRaster, HitRecord, LidarSpec,
    PinholeSpec, Primitive, Scene, Shape, YawBox,
};

use crate::errors::{core_err, InvalidParameterError, ShapeError};
use crate::pool::detached;
use crate::validate;

/// A (4, 4) float64 rigid transform -> Isometry3, rejecting non-rigid matrices.
fn isometry(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Isometry3<f64>> {
    let (r, t) = validate::rigid_pose(obj, name)?;
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(Translation3::from(t), rot))
}

fn ids<'py, T: numpy::Element + Copy>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    n: usize,
) -> PyResult<Vec<T>> {
    let arr = validate::array::<T>(obj, name, &[Some(n)], &format!("({n},)"))?;
    Ok(arr.as_slice()?.to_vec())
}

/// Split hit records into numpy arrays of the given leading shape, returned as a dict:
/// t float64, material uint8, object int32, instance int32, face uint8, cos_incidence
/// float32, and with `geometry` also normal (.., 3) and point (.., 3) float32.
fn records_to_dict<'py>(
    py: Python<'py>,
    records: Vec<HitRecord>,
    shape: &[usize],
    geometry: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let n = records.len();
    let mut t = Vec::with_capacity(n);
    let mut material = Vec::with_capacity(n);
    let mut object = Vec::with_capacity(n);
    let mut instance = Vec::with_capacity(n);
    let mut face = Vec::with_capacity(n);
    let mut cos = Vec::with_capacity(n);
    let extra = if geometry { 3 * n } else { 0 };
    let mut normal = Vec::with_capacity(extra);
    let mut point = Vec::with_capacity(extra);
    for r in &records {
        t.push(r.t);
        material.push(r.material);
        object.push(r.object);
        instance.push(r.instance);
        face.push(r.face);
        cos.push(r.cos_incidence);
        if geometry {
            normal.extend_from_slice(&r.normal);
            point.extend_from_slice(&r.point);
        }
    }
    let mut shape3 = shape.to_vec();
    shape3.push(3);
    let err = |e: numpy::ndarray::ShapeError| ShapeError::new_err(format!("hit records: {e}"));
    let dict = PyDict::new(py);
    let put = |key: &str, value: Bound<'py, PyAny>| dict.set_item(key, value);
    put("t", arr(py, t, shape).map_err(err)?)?;
    put("material", arr(py, material, shape).map_err(err)?)?;
    put("object", arr(py, object, shape).map_err(err)?)?;
    put("instance", arr(py, instance, shape).map_err(err)?)?;
    put("face", arr(py, face, shape).map_err(err)?)?;
    put("cos_incidence", arr(py, cos, shape).map_err(err)?)?;
    if geometry {
        put("normal", arr(py, normal, &shape3).map_err(err)?)?;
        put("point", arr(py, point, &shape3).map_err(err)?)?;
    }
    Ok(dict)
}

fn arr<'py, T: numpy::Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> Result<Bound<'py, PyAny>, numpy::ndarray::ShapeError> {
    let a: ArrayD<T> = ArrayD::from_shape_vec(IxDyn(shape), data)?;
    let out: Bound<'py, PyArrayDyn<T>> = a.into_pyarray(py);
    Ok(out.into_any())
}

/// SimScene(boxes, box_material, box_object, box_instance, cylinders, cylinder_material,
/// cylinder_object, cylinder_instance, ground_materials, ground_origin, resolution,
/// outside_material)
///
/// A static scene for ray casting: flat ground z = 0 whose material per BEV cell is
/// ground_materials ((ny, nx) uint8, row = iy - iy0, column = ix - ix0, cells of `resolution`
/// meters, ground_origin = (ix0, iy0)), outside_material beyond it; boxes (M, 7) float64
/// [cx, cy, half_x, half_y, yaw, z0, z1] rotated by yaw about z; cylinders (P, 5) float64
/// [cx, cy, radius, z0, z1]; per primitive a material (uint8), object index (int32 >= 0) and
/// ground-truth instance id (int32, 0 = none). Primitives are numbered boxes first.
#[pyclass(frozen, module = "uplam._core")]
pub struct SimScene {
    scene: Scene,
    num_boxes: usize,
}

#[pymethods]
impl SimScene {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (boxes, box_material, box_object, box_instance, cylinders,
        cylinder_material, cylinder_object, cylinder_instance, ground_materials, ground_origin,
        resolution, outside_material))]
    fn new(
        py: Python<'_>,
        boxes: &Bound<'_, PyAny>,
        box_material: &Bound<'_, PyAny>,
        box_object: &Bound<'_, PyAny>,
        box_instance: &Bound<'_, PyAny>,
        cylinders: &Bound<'_, PyAny>,
        cylinder_material: &Bound<'_, PyAny>,
        cylinder_object: &Bound<'_, PyAny>,
        cylinder_instance: &Bound<'_, PyAny>,
        ground_materials: &Bound<'_, PyAny>,
        ground_origin: (Bound<'_, PyAny>, Bound<'_, PyAny>),
        resolution: f64,
        outside_material: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let ground_ix0: i64 = validate::integer(&ground_origin.0, "ground_origin[0] (ix0)")?;
        let ground_iy0: i64 = validate::integer(&ground_origin.1, "ground_origin[1] (iy0)")?;
        let outside_material: u8 = validate::integer(outside_material, "outside_material")?;
        let b = validate::array::<f64>(boxes, "boxes", &[None, Some(7)], "(M, 7)")?;
        let nb = b.shape()[0];
        let bm = ids::<u8>(box_material, "box_material", nb)?;
        let bo = ids::<i32>(box_object, "box_object", nb)?;
        let bi = ids::<i32>(box_instance, "box_instance", nb)?;
        let c = validate::array::<f64>(cylinders, "cylinders", &[None, Some(5)], "(P, 5)")?;
        let nc = c.shape()[0];
        let cm = ids::<u8>(cylinder_material, "cylinder_material", nc)?;
        let co = ids::<i32>(cylinder_object, "cylinder_object", nc)?;
        let ci = ids::<i32>(cylinder_instance, "cylinder_instance", nc)?;
        let g = validate::array::<u8>(
            ground_materials,
            "ground_materials",
            &[None, None],
            "(ny, nx)",
        )?;
        let (ny, nx) = (g.shape()[0], g.shape()[1]);
        let ground_vec = g.as_slice()?.to_vec();
        let bs = b.as_slice()?;
        let cs = c.as_slice()?;
        let mut prims = Vec::with_capacity(nb + nc);
        for i in 0..nb {
            let v = &bs[7 * i..7 * i + 7];
            prims.push(Primitive {
                shape: Shape::Box(YawBox::new([v[0], v[1]], [v[2], v[3]], v[4], v[5], v[6])),
                material: bm[i],
                object: bo[i],
                instance: bi[i],
            });
        }
        for i in 0..nc {
            let v = &cs[5 * i..5 * i + 5];
            prims.push(Primitive {
                shape: Shape::Cylinder(Cylinder {
                    center: [v[0], v[1]],
                    radius: v[2],
                    z0: v[3],
                    z1: v[4],
                }),
                material: cm[i],
                object: co[i],
                instance: ci[i],
            });
        }
        let scene = py
            .detach(|| {
                let ground = GroundRaster::new(
                    ground_ix0,
                    ground_iy0,
                    nx,
                    ny,
                    resolution,
                    ground_vec,
                    outside_material,
                )?;
                Scene::new(prims, ground)
            })
            .map_err(core_err)?;
        Ok(SimScene {
            scene,
            num_boxes: nb,
        })
    }

    /// Number of primitives (boxes + cylinders).
    #[getter]
    fn num_primitives(&self) -> usize {
        self.scene.primitives().len()
    }

    /// Number of boxes (primitive indices below this are boxes).
    #[getter]
    fn num_boxes(&self) -> usize {
        self.num_boxes
    }

    /// lidar_scan(pose_world_lidar, elevations, azimuth_steps, min_range, max_range) -> dict
    ///
    /// One revolution: ray (beam b, step a) has elevation elevations[b] (radians, (B,)
    /// float64) and azimuth 2 pi a / azimuth_steps counter-clockwise from the LiDAR +x axis.
    /// Arrays of shape (B, azimuth_steps): t = range in meters (inf = no return, also below
    /// min_range or beyond max_range), material (255 = none), object (-1 = ground/none),
    /// instance, face, cos_incidence (|cos| of ray vs surface normal).
    fn lidar_scan<'py>(
        &self,
        py: Python<'py>,
        pose_world_lidar: &Bound<'py, PyAny>,
        elevations: &Bound<'py, PyAny>,
        azimuth_steps: &Bound<'py, PyAny>,
        min_range: f64,
        max_range: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let azimuth_steps: usize = validate::integer(azimuth_steps, "azimuth_steps")?;
        let pose = isometry(pose_world_lidar, "pose_world_lidar")?;
        let elev = validate::array::<f64>(elevations, "elevations", &[None], "(B,)")?;
        let spec = LidarSpec {
            elevations: elev.as_slice()?.to_vec(),
            azimuth_steps,
            min_range,
            max_range,
        };
        let scene = &self.scene;
        let records = detached(py, || lidar_scan(scene, &pose, &spec))?;
        records_to_dict(py, records, &[spec.elevations.len(), azimuth_steps], false)
    }

    /// render_camera(pose_world_camera, intrinsics, width, height, max_depth) -> dict
    ///
    /// One ray through each pixel center (OpenCV camera frame: x right, y down, z forward);
    /// intrinsics (3, 3) float64 K. Arrays of shape (height, width): t = depth along the
    /// optical axis in meters (inf = nothing up to max_depth), material (255 = nothing),
    /// object, instance, face, cos_incidence; normal and point (height, width, 3) float32,
    /// world frame (point NaN where nothing was hit).
    fn render_camera<'py>(
        &self,
        py: Python<'py>,
        pose_world_camera: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        width: &Bound<'py, PyAny>,
        height: &Bound<'py, PyAny>,
        max_depth: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let width: usize = validate::integer(width, "width")?;
        let height: usize = validate::integer(height, "height")?;
        let pose = isometry(pose_world_camera, "pose_world_camera")?;
        let k = validate::array::<f64>(intrinsics, "intrinsics", &[Some(3), Some(3)], "(3, 3)")?;
        let k = k.as_slice()?;
        if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(InvalidParameterError::new_err(
                "intrinsics: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)",
            ));
        }
        let spec = PinholeSpec {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            width,
            height,
            max_depth,
        };
        let scene = &self.scene;
        let records = detached(py, || render_camera(scene, &pose, &spec))?;
        records_to_dict(py, records, &[height, width], true)
    }

    /// cast_rays(origins, dirs, t_max) -> dict
    ///
    /// origins, dirs: (N, 3) float64 world frame (dirs need not be unit: t is in units of
    /// their length; a zero direction hits nothing); t_max: (N,) or (1,) float64 limits.
    /// Arrays of shape (N,) as in lidar_scan, plus normal and point (N, 3) float32.
    fn cast_rays<'py>(
        &self,
        py: Python<'py>,
        origins: &Bound<'py, PyAny>,
        dirs: &Bound<'py, PyAny>,
        t_max: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let o = validate::array::<f64>(origins, "origins", &[None, Some(3)], "(N, 3)")?;
        let n = o.shape()[0];
        let d = validate::array::<f64>(dirs, "dirs", &[Some(n), Some(3)], &format!("({n}, 3)"))?;
        let t = validate::array::<f64>(t_max, "t_max", &[None], "(N,) or (1,)")?;
        let (os, ds, ts) = (o.as_slice()?, d.as_slice()?, t.as_slice()?);
        let scene = &self.scene;
        let records = detached(py, || cast_rays(scene, os, ds, ts))?;
        records_to_dict(py, records, &[n], true)
    }
}

fn shape_of(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<usize>> {
    let arr = obj
        .cast::<numpy::PyUntypedArray>()
        .map_err(|_| ShapeError::new_err(format!("{name}: expected a numpy array")))?;
    Ok(arr.shape().to_vec())
}

/// gaussian_blur(image, sigma, truncate=4.0) -> (H, W, C) float32
///
/// Separable Gaussian blur of image (H, W, C) float32 over H and W with edge clamping
/// (scipy.ndimage.gaussian_filter(image, (sigma, sigma, 0), mode="nearest")).
#[pyfunction]
#[pyo3(signature = (image, sigma, truncate=4.0))]
fn gaussian_blur<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    sigma: f64,
    truncate: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let img = validate::array::<f32>(image, "image", &[None, None, None], "(H, W, C)")?;
    let sh = shape_of(image, "image")?;
    let data = img.as_slice()?;
    let out = detached(py, || {
        evidence::gaussian_blur(data, sh[0], sh[1], sh[2], sigma, truncate)
    })?;
    arr(py, out, &sh).map_err(|e| ShapeError::new_err(format!("image: {e}")))
}

/// evidential_logits(scores, distance, noise, presence, noise_factor, miscalibration,
/// miscalibration_factor, score_noise, noise_distance, min_uncertainty, max_uncertainty,
/// sharpness) -> (logits, alpha, winner)
///
/// The last step of the simulated perception (calibrated evidence, see
/// uplam.simulation.perception): scores (H, W, C) float32 with C = K + 1 (void last),
/// distance (H, W) float32 meters; noise and presence (hc, wc, C) float32 on one coarse grid
/// and miscalibration (hm, wm) float32, upsampled bilinearly by their factors. Returns logits
/// (H, W, K) float32, alpha = softplus(logits) + 1 (H, W, K) float32 and the argmax over all
/// C channels (H, W) uint8.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn evidential_logits<'py>(
    py: Python<'py>,
    scores: &Bound<'py, PyAny>,
    distance: &Bound<'py, PyAny>,
    noise: &Bound<'py, PyAny>,
    presence: &Bound<'py, PyAny>,
    noise_factor: &Bound<'py, PyAny>,
    miscalibration: &Bound<'py, PyAny>,
    miscalibration_factor: &Bound<'py, PyAny>,
    score_noise: f32,
    noise_distance: f32,
    min_uncertainty: f32,
    max_uncertainty: f32,
    sharpness: f32,
) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
    let noise_factor: usize = validate::integer(noise_factor, "noise_factor")?;
    let miscalibration_factor: usize =
        validate::integer(miscalibration_factor, "miscalibration_factor")?;
    let sc = validate::array::<f32>(scores, "scores", &[None, None, None], "(H, W, C)")?;
    let sh = shape_of(scores, "scores")?;
    let (h, w, c) = (sh[0], sh[1], sh[2]);
    let dist = validate::array::<f32>(
        distance,
        "distance",
        &[Some(h), Some(w)],
        &format!("({h}, {w})"),
    )?;
    let nz = validate::array::<f32>(
        noise,
        "noise",
        &[None, None, Some(c)],
        &format!("(hc, wc, {c})"),
    )?;
    let nsh = shape_of(noise, "noise")?;
    let pr = validate::array::<f32>(
        presence,
        "presence",
        &[Some(nsh[0]), Some(nsh[1]), Some(c)],
        &format!("({}, {}, {c})", nsh[0], nsh[1]),
    )?;
    let mc = validate::array::<f32>(miscalibration, "miscalibration", &[None, None], "(hm, wm)")?;
    let msh = shape_of(miscalibration, "miscalibration")?;
    let model = LogitModel {
        channels: c,
        score_noise,
        noise_distance,
        min_uncertainty,
        max_uncertainty,
        sharpness,
    };
    let (sc, dist, nz, pr, mc) = (
        sc.as_slice()?,
        dist.as_slice()?,
        nz.as_slice()?,
        pr.as_slice()?,
        mc.as_slice()?,
    );
    let ev = detached(py, || {
        let coarse = |data, channels| CoarseField {
            data,
            hc: nsh[0],
            wc: nsh[1],
            channels,
            factor: noise_factor,
        };
        let calib = CoarseField {
            data: mc,
            hc: msh[0],
            wc: msh[1],
            channels: 1,
            factor: miscalibration_factor,
        };
        evidence::evidential_logits(
            sc,
            dist,
            h,
            w,
            &coarse(nz, c),
            &coarse(pr, c),
            &calib,
            &model,
        )
    })?;
    let err = |e: numpy::ndarray::ShapeError| ShapeError::new_err(format!("scores: {e}"));
    let k = c.saturating_sub(1);
    let logits = arr(py, ev.logits, &[h, w, k]).map_err(err)?;
    let alpha = arr(py, ev.alpha, &[h, w, k]).map_err(err)?;
    let winner = arr(py, ev.winner, &[h, w]).map_err(err)?;
    pyo3::types::PyTuple::new(py, [logits, alpha, winner])
}

fn triple(v: &[f32], name: &str) -> PyResult<[f32; 3]> {
    v.try_into()
        .map_err(|_| ShapeError::new_err(format!("{name}: expected 3 values, got {}", v.len())))
}

/// shade_rgb(material, object, face, instance, normal, point, depth, material_colors,
/// object_colors, landmark_boxes, *, ...) -> (H, W, 3) uint8
///
/// The RGB image of a camera render (the arrays render_camera returns) under the shading
/// parameters documented in uplam.simulation.camera; deterministic for noise_seed.
#[pyfunction]
#[pyo3(signature = (material, object, face, instance, normal, point, depth, material_colors,
    object_colors, landmark_boxes, *, sign_material, sign_back_color, light_material,
    lamp_phase, lamp_radius, lamp_heights, lamp_colors, lamp_dim, sun, ambient, diffuse,
    textures, haze_distance, sky_color, sky_gradient, exposure, pixel_noise, noise_seed))]
#[allow(clippy::too_many_arguments)]
fn shade_rgb<'py>(
    py: Python<'py>,
    material: &Bound<'py, PyAny>,
    object: &Bound<'py, PyAny>,
    face: &Bound<'py, PyAny>,
    instance: &Bound<'py, PyAny>,
    normal: &Bound<'py, PyAny>,
    point: &Bound<'py, PyAny>,
    depth: &Bound<'py, PyAny>,
    material_colors: &Bound<'py, PyAny>,
    object_colors: &Bound<'py, PyAny>,
    landmark_boxes: &Bound<'py, PyAny>,
    sign_material: &Bound<'py, PyAny>,
    sign_back_color: Vec<f32>,
    light_material: &Bound<'py, PyAny>,
    lamp_phase: &Bound<'py, PyAny>,
    lamp_radius: f32,
    lamp_heights: Vec<f32>,
    lamp_colors: Vec<Vec<f32>>,
    lamp_dim: f32,
    sun: Vec<f32>,
    ambient: f32,
    diffuse: f32,
    textures: Vec<(f32, f32, u64)>,
    haze_distance: f32,
    sky_color: Vec<f32>,
    sky_gradient: (f32, f32),
    exposure: Vec<f32>,
    pixel_noise: f32,
    noise_seed: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let sign_material: u8 = validate::integer(sign_material, "sign_material")?;
    let light_material: u8 = validate::integer(light_material, "light_material")?;
    let lamp_phase: i64 = validate::integer(lamp_phase, "lamp_phase")?;
    let noise_seed: u64 = validate::integer(noise_seed, "noise_seed")?;
    let mat = validate::array::<u8>(material, "material", &[None, None], "(H, W)")?;
    let sh = shape_of(material, "material")?;
    let (h, w) = (sh[0], sh[1]);
    let hw = [Some(h), Some(w)];
    let hw3 = [Some(h), Some(w), Some(3)];
    let txt = format!("({h}, {w})");
    let txt3 = format!("({h}, {w}, 3)");
    let obj = validate::array::<i32>(object, "object", &hw, &txt)?;
    let fc = validate::array::<u8>(face, "face", &hw, &txt)?;
    let ins = validate::array::<i32>(instance, "instance", &hw, &txt)?;
    let nrm = validate::array::<f32>(normal, "normal", &hw3, &txt3)?;
    let pt = validate::array::<f32>(point, "point", &hw3, &txt3)?;
    let dp = validate::array::<f64>(depth, "depth", &hw, &txt)?;
    let mc = validate::array::<f32>(
        material_colors,
        "material_colors",
        &[Some(256), Some(3)],
        "(256, 3)",
    )?;
    let oc = validate::array::<f32>(object_colors, "object_colors", &[None, Some(3)], "(N, 3)")?;
    let lb = validate::array::<f64>(landmark_boxes, "landmark_boxes", &[None, Some(7)], "(M, 7)")?;
    if lamp_heights.len() != 3 || lamp_colors.len() != 3 || textures.len() != 2 {
        return Err(ShapeError::new_err(
            "lamp_heights and lamp_colors need 3 entries, textures 2",
        ));
    }
    let lamp_colors = [
        triple(&lamp_colors[0], "lamp_colors")?,
        triple(&lamp_colors[1], "lamp_colors")?,
        triple(&lamp_colors[2], "lamp_colors")?,
    ];
    let view = RenderView {
        h,
        w,
        material: mat.as_slice()?,
        object: obj.as_slice()?,
        face: fc.as_slice()?,
        instance: ins.as_slice()?,
        normal: nrm.as_slice()?,
        point: pt.as_slice()?,
        depth: dp.as_slice()?,
    };
    let params = Shading {
        material_colors: mc.as_slice()?,
        object_colors: oc.as_slice()?,
        sign_material,
        sign_back_color: triple(&sign_back_color, "sign_back_color")?,
        light_material,
        landmark_boxes: lb.as_slice()?,
        lamp_phase,
        lamp_radius,
        lamp_heights: [lamp_heights[0], lamp_heights[1], lamp_heights[2]],
        lamp_colors,
        lamp_dim,
        sun: triple(&sun, "sun")?,
        ambient,
        diffuse,
        textures: [textures[0], textures[1]],
        haze_distance,
        sky_color: triple(&sky_color, "sky_color")?,
        sky_gradient,
        exposure: triple(&exposure, "exposure")?,
        pixel_noise,
        noise_seed,
    };
    let img = detached(py, || shading::shade_rgb(&view, &params))?;
    arr(py, img, &[h, w, 3]).map_err(|e| ShapeError::new_err(format!("material: {e}")))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<SimScene>()?;
    m.add_function(wrap_pyfunction!(gaussian_blur, m)?)?;
    m.add_function(wrap_pyfunction!(evidential_logits, m)?)?;
    m.add_function(wrap_pyfunction!(shade_rgb, m)?)?;
    Ok(())
}
