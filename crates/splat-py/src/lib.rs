//! qsgf._splat: the PyO3 layer over splat-core. It only validates arguments, borrows the
//! caller's contiguous numpy arrays without copying, releases the GIL and calls the core.
//! Torch lives one level up, in python/qsgf/render.py.

use numpy::{Element, IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyMemoryError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};
use rayon::{ThreadPool, ThreadPoolBuilder};
use splat_core::{Camera, ForwardState, Gaussians, Real, Settings, TooManyPairs, Upstream, DEFAULT_MAX_PAIR_BYTES};
use std::sync::{Arc, Mutex};

/// Large freed blocks are kept for the next call (splat_core::block_cache: the page faults of
/// fresh work lists were a fifth of a call's CPU time); `QSGF_BLOCK_CACHE=0` turns it off.
#[global_allocator]
static ALLOCATOR: splat_core::BlockCache = splat_core::BlockCache::new();

static POOL: Mutex<Option<Arc<ThreadPool>>> = Mutex::new(None);

fn build_pool(threads: usize) -> PyResult<Arc<ThreadPool>> {
    ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("qsgf-splat-{i}"))
        .build()
        .map(Arc::new)
        .map_err(|e| PyValueError::new_err(format!("cannot start {threads} threads: {e}")))
}

/// The pool every call runs in: RAYON_NUM_THREADS (or all cores) until `set_num_threads`.
fn pool() -> PyResult<Arc<ThreadPool>> {
    let mut guard = POOL.lock().unwrap();
    if guard.is_none() {
        // 0 lets rayon read RAYON_NUM_THREADS, else use every core.
        *guard = Some(build_pool(0)?);
    }
    Ok(guard.as_ref().unwrap().clone())
}

/// The most threads `set_num_threads` starts: more only spend seconds creating them.
const MAX_THREADS: usize = 1024;

/// Sets the number of threads of every later rasterizer call (1 <= n <= MAX_THREADS).
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<()> {
    if !(1..=MAX_THREADS).contains(&n) {
        return Err(PyValueError::new_err(format!("set_num_threads: n must be between 1 and {MAX_THREADS}, got {n}")));
    }
    *POOL.lock().unwrap() = Some(build_pool(n)?);
    Ok(())
}

/// The number of threads the rasterizer uses.
#[pyfunction]
fn get_num_threads() -> PyResult<usize> {
    Ok(pool()?.current_num_threads())
}

/// The environment variable that overrides [`DEFAULT_MAX_PAIR_BYTES`], in bytes.
const MAX_BYTES_VAR: &str = "QSGF_MAX_RENDER_BYTES";

/// The limit on a call's (tile, Gaussian) pair buffers: `QSGF_MAX_RENDER_BYTES` where it is
/// set (read at every call), else the core's default.
fn max_pair_bytes() -> PyResult<u64> {
    let value = match std::env::var(MAX_BYTES_VAR) {
        Err(std::env::VarError::NotPresent) => return Ok(DEFAULT_MAX_PAIR_BYTES),
        Err(std::env::VarError::NotUnicode(v)) => v.to_string_lossy().into_owned(),
        Ok(v) if v.trim().is_empty() => return Ok(DEFAULT_MAX_PAIR_BYTES),
        Ok(v) => v,
    };
    value.trim().parse().map_err(|_| {
        PyValueError::new_err(format!("{MAX_BYTES_VAR} must be a whole number of bytes (e.g. {} for 16 GiB), got {value:?}", 16u64 << 30))
    })
}

static RENDER_TOO_LARGE: PyOnceLock<Py<PyType>> = PyOnceLock::new();

/// `qsgf._splat.RenderTooLarge`, raised for a call over the pair limit: a ValueError (the
/// call is too large for the limit) and a MemoryError (what the limit prevents).
fn render_too_large(py: Python<'_>) -> PyResult<&Bound<'_, PyType>> {
    let ty = RENDER_TOO_LARGE.get_or_try_init(py, || -> PyResult<_> {
        let bases = PyTuple::new(py, [py.get_type::<PyValueError>(), py.get_type::<PyMemoryError>()])?;
        let dict = PyDict::new(py);
        dict.set_item("__module__", "qsgf._splat")?;
        dict.set_item("__doc__", "A render whose tile-Gaussian pair buffers would exceed QSGF_MAX_RENDER_BYTES.")?;
        Ok(py.get_type::<PyType>().call1(("RenderTooLarge", bases, dict))?.cast_into::<PyType>()?.unbind())
    })?;
    Ok(ty.bind(py))
}

fn too_large(py: Python<'_>, e: &TooManyPairs) -> PyErr {
    match render_too_large(py) {
        Ok(ty) => PyErr::from_type(ty.clone(), format!("rasterize: {}", e.message(MAX_BYTES_VAR))),
        Err(err) => err,
    }
}

fn dtype_name<T: Real>() -> &'static str {
    if std::mem::size_of::<T>() == 4 {
        "float32"
    } else {
        "float64"
    }
}

/// Borrows `obj` as a C-contiguous array of `T` whose shape matches `shape` (None: any).
fn borrow<'py, T: Real + Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    shape: &[Option<usize>],
    dims: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let arr = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
        let got = obj
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| obj.get_type().name().map(|n| n.to_string()).unwrap_or_default());
        PyTypeError::new_err(format!("{name} must be a {} array of shape {dims}, got {got}", dtype_name::<T>()))
    })?;
    let got: Vec<usize> = arr.shape().to_vec();
    let fits = got.len() == shape.len() && got.iter().zip(shape).all(|(g, s)| s.is_none_or(|s| s == *g));
    if !fits {
        return Err(PyValueError::new_err(format!("{name} must have shape {dims}, got {got:?}")));
    }
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!("{name} must be C-contiguous")));
    }
    Ok(arr.readonly())
}

fn slice<'a, T: Element>(a: &'a PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous")))
}

/// Validates `viewmats` (B, 4, 4) and `Ks` (B, 3, 3), float64, into cameras.
fn cameras(viewmats: &Bound<'_, PyAny>, ks: &Bound<'_, PyAny>, batch: usize) -> PyResult<Vec<Camera>> {
    let v = borrow::<f64>(viewmats, "viewmats", &[Some(batch), Some(4), Some(4)], "(B, 4, 4)")?;
    let k = borrow::<f64>(ks, "Ks", &[Some(batch), Some(3), Some(3)], "(B, 3, 3)")?;
    let (v, k) = (slice(&v, "viewmats")?, slice(&k, "Ks")?);
    (0..batch)
        .map(|b| {
            let vm: [f64; 16] = v[16 * b..16 * b + 16].try_into().unwrap();
            let km: [f64; 9] = k[9 * b..9 * b + 9].try_into().unwrap();
            if !vm.iter().all(|x| x.is_finite()) {
                return Err(PyValueError::new_err(format!("viewmats[{b}] has non-finite values")));
            }
            if vm[12..] != [0.0, 0.0, 0.0, 1.0] {
                return Err(PyValueError::new_err(format!("viewmats[{b}] must have last row [0, 0, 0, 1], got {:?}", &vm[12..])));
            }
            if !km.iter().all(|x| x.is_finite()) {
                return Err(PyValueError::new_err(format!("Ks[{b}] has non-finite values")));
            }
            if km[1] != 0.0 || km[3] != 0.0 || km[6..] != [0.0, 0.0, 1.0] || km[0] <= 0.0 || km[4] <= 0.0 {
                return Err(PyValueError::new_err(format!(
                    "Ks[{b}] must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {km:?}"
                )));
            }
            Ok(Camera::from_row_major(&vm, &km))
        })
        .collect()
}

enum StateData {
    F32(ForwardState<f32>),
    F64(ForwardState<f64>),
}

/// What `forward` leaves for `backward`: tile lists, per-pixel transmittance and stop
/// positions, cameras and settings. The Gaussians themselves are passed again.
#[pyclass(module = "qsgf._splat", frozen)]
struct RasterState {
    data: StateData,
    cameras: Vec<Camera>,
    width: usize,
    height: usize,
    near: f64,
    eps2d: f64,
    background: Vec<f64>,
    batch: usize,
    count: usize,
    channels: usize,
}

#[pymethods]
impl RasterState {
    /// Number of (tile, Gaussian) pairs over the batch: the work the blending loops saw.
    #[getter]
    fn pairs(&self) -> usize {
        match &self.data {
            StateData::F32(s) => s.pairs(),
            StateData::F64(s) => s.pairs(),
        }
    }
    #[getter]
    fn dtype(&self) -> &'static str {
        match &self.data {
            StateData::F32(_) => "float32",
            StateData::F64(_) => "float64",
        }
    }
}

struct Inputs<'py, T: Element> {
    means: PyReadonlyArrayDyn<'py, T>,
    quats: PyReadonlyArrayDyn<'py, T>,
    scales: PyReadonlyArrayDyn<'py, T>,
    opacities: PyReadonlyArrayDyn<'py, T>,
    features: PyReadonlyArrayDyn<'py, T>,
    batch: usize,
    count: usize,
    channels: usize,
}

impl<'py, T: Real + Element> Inputs<'py, T> {
    fn borrow(args: [&Bound<'py, PyAny>; 5]) -> PyResult<Self> {
        let [means, quats, scales, opacities, features] = args;
        let means = borrow::<T>(means, "means", &[None, None, Some(3)], "(B, N, 3)")?;
        let (batch, count) = (means.shape()[0], means.shape()[1]);
        let (b, n) = (Some(batch), Some(count));
        let quats = borrow::<T>(quats, "quats", &[b, n, Some(4)], &format!("(B, N, 4) = ({batch}, {count}, 4)"))?;
        let scales = borrow::<T>(scales, "scales", &[b, n, Some(3)], &format!("(B, N, 3) = ({batch}, {count}, 3)"))?;
        let opacities = borrow::<T>(opacities, "opacities", &[b, n], &format!("(B, N) = ({batch}, {count})"))?;
        let features = borrow::<T>(features, "features", &[b, n, None], &format!("(B, N, C) = ({batch}, {count}, C)"))?;
        let channels = features.shape()[2];
        if channels == 0 {
            return Err(PyValueError::new_err("features must have at least one channel (C >= 1)"));
        }
        if batch == 0 {
            return Err(PyValueError::new_err("means must hold at least one scene (B >= 1)"));
        }
        Ok(Inputs { means, quats, scales, opacities, features, batch, count, channels })
    }

    fn gaussians(&self) -> PyResult<Gaussians<'_, T>> {
        Ok(Gaussians {
            means: slice(&self.means, "means")?,
            quats: slice(&self.quats, "quats")?,
            scales: slice(&self.scales, "scales")?,
            opacities: slice(&self.opacities, "opacities")?,
            features: slice(&self.features, "features")?,
            batch: self.batch,
            count: self.count,
            channels: self.channels,
        })
    }
}

/// The values the renderer contract requires: all finite, scales >= 0, opacities in [0, 1]
/// (one pass over the inputs, cheaper than the torch reductions it replaces).
fn check_values<T: Real>(gs: &Gaussians<'_, T>) -> PyResult<()> {
    let named = [("means", gs.means), ("quats", gs.quats), ("scales", gs.scales), ("opacities", gs.opacities), ("features", gs.features)];
    let inf = T::infinity();
    for (name, values) in named {
        if !all_of(values, |x| x.abs() < inf) {
            return Err(PyValueError::new_err(format!("{name} holds NaN or infinite values")));
        }
    }
    if !all_of(gs.scales, |x| x >= T::zero()) {
        return Err(PyValueError::new_err("scales must be >= 0 (standard deviations, already activated)"));
    }
    if !all_of(gs.opacities, |x| x >= T::zero() && x <= T::one()) {
        return Err(PyValueError::new_err("opacities must lie in [0, 1] (already activated; 0 marks padding)"));
    }
    Ok(())
}

/// Whether `ok` holds for every value (false for NaN when `ok` is a comparison): within
/// blocks of 1024 without a branch per value, which the compiler vectorises, where an
/// early-exit `all` compiles to one compare and branch per value (40 % of a forward call
/// at 100k Gaussians that are all culled).
fn all_of<T: Real>(values: &[T], ok: impl Fn(T) -> bool) -> bool {
    values.chunks(1024).all(|block| block.iter().fold(true, |acc, &x| acc & ok(x)))
}

fn to_array<'py, T: Element>(py: Python<'py>, v: Vec<T>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    Ok(v.into_pyarray(py).reshape(shape.to_vec())?.into_any())
}

type ForwardResult<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, RasterState);

#[allow(clippy::too_many_arguments)]
fn forward_typed<'py, T: Real + Element>(
    py: Python<'py>,
    args: [&Bound<'py, PyAny>; 5],
    viewmats: &Bound<'py, PyAny>,
    ks: &Bound<'py, PyAny>,
    width: usize,
    height: usize,
    near: f64,
    eps2d: f64,
    background: Option<&Bound<'py, PyAny>>,
    wrap: fn(ForwardState<T>) -> StateData,
) -> PyResult<ForwardResult<'py>> {
    let inputs = Inputs::<T>::borrow(args)?;
    let cams = cameras(viewmats, ks, inputs.batch)?;
    let max_pair_bytes = max_pair_bytes()?;
    let c = inputs.channels;
    let background: Vec<f64> = match background {
        None => vec![0.0; c],
        Some(bg) => {
            let bg = borrow::<f64>(bg, "background", &[Some(c)], &format!("(C,) = ({c},)"))?;
            let v = slice(&bg, "background")?.to_vec();
            if !v.iter().all(|x| x.is_finite()) {
                return Err(PyValueError::new_err("background has non-finite values"));
            }
            v
        }
    };
    let settings = Settings { width, height, near, eps2d, background: background.iter().map(|&x| T::of(x)).collect(), max_pair_bytes };
    let gs = inputs.gaussians()?;
    py.detach(|| check_values(&gs))?;
    let pool = pool()?;
    let (img, state) = py.detach(|| pool.install(|| splat_core::forward(&gs, &cams, &settings))).map_err(|e| too_large(py, &e))?;
    let (b, h, w) = (inputs.batch, height, width);
    Ok((
        to_array(py, img.features, &[b, h, w, c])?,
        to_array(py, img.alpha, &[b, h, w])?,
        to_array(py, img.depth, &[b, h, w])?,
        RasterState {
            data: wrap(state),
            cameras: cams,
            width,
            height,
            near,
            eps2d,
            background,
            batch: inputs.batch,
            count: inputs.count,
            channels: c,
        },
    ))
}

/// Renders B images of B scenes; see python/qsgf/_splat.pyi.
#[pyfunction]
#[pyo3(signature = (means, quats, scales, opacities, features, viewmats, Ks, width, height, near=0.01, eps2d=0.3, background=None))]
#[allow(clippy::too_many_arguments, non_snake_case)]
fn forward<'py>(
    py: Python<'py>,
    means: &Bound<'py, PyAny>,
    quats: &Bound<'py, PyAny>,
    scales: &Bound<'py, PyAny>,
    opacities: &Bound<'py, PyAny>,
    features: &Bound<'py, PyAny>,
    viewmats: &Bound<'py, PyAny>,
    Ks: &Bound<'py, PyAny>,
    width: usize,
    height: usize,
    near: f64,
    eps2d: f64,
    background: Option<&Bound<'py, PyAny>>,
) -> PyResult<ForwardResult<'py>> {
    if width == 0 || height == 0 {
        return Err(PyValueError::new_err(format!("width and height must be >= 1, got {width} x {height}")));
    }
    if !(near.is_finite() && near > 0.0) {
        return Err(PyValueError::new_err(format!("near must be finite and > 0, got {near}")));
    }
    if !(eps2d.is_finite() && eps2d >= 0.0) {
        return Err(PyValueError::new_err(format!("eps2d must be finite and >= 0, got {eps2d}")));
    }
    let args = [means, quats, scales, opacities, features];
    if means.cast::<PyArrayDyn<f32>>().is_ok() {
        forward_typed::<f32>(py, args, viewmats, Ks, width, height, near, eps2d, background, StateData::F32)
    } else {
        forward_typed::<f64>(py, args, viewmats, Ks, width, height, near, eps2d, background, StateData::F64)
    }
}

type Grads<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>);

fn backward_typed<'py, T: Real + Element>(
    py: Python<'py>,
    st: &RasterState,
    state: &ForwardState<T>,
    args: [&Bound<'py, PyAny>; 5],
    grads: [&Bound<'py, PyAny>; 3],
) -> PyResult<Grads<'py>> {
    let inputs = Inputs::<T>::borrow(args)?;
    if (inputs.batch, inputs.count, inputs.channels) != (st.batch, st.count, st.channels) {
        return Err(PyValueError::new_err(format!(
            "means/features describe (B, N, C) = ({}, {}, {}) but the state was made for ({}, {}, {})",
            inputs.batch, inputs.count, inputs.channels, st.batch, st.count, st.channels
        )));
    }
    let (b, h, w, c, n) = (st.batch, st.height, st.width, st.channels, st.count);
    let dims = format!("(B, H, W) = ({b}, {h}, {w})");
    let gf =
        borrow::<T>(grads[0], "grad_features", &[Some(b), Some(h), Some(w), Some(c)], &format!("(B, H, W, C) = ({b}, {h}, {w}, {c})"))?;
    let ga = borrow::<T>(grads[1], "grad_alpha", &[Some(b), Some(h), Some(w)], &dims)?;
    let gd = borrow::<T>(grads[2], "grad_depth", &[Some(b), Some(h), Some(w)], &dims)?;
    let upstream = Upstream { features: slice(&gf, "grad_features")?, alpha: slice(&ga, "grad_alpha")?, depth: slice(&gd, "grad_depth")? };
    // The forward pass bounded the backward's partials with its own pair buffers.
    let background = st.background.iter().map(|&x| T::of(x)).collect();
    let settings = Settings { width: w, height: h, near: st.near, eps2d: st.eps2d, background, max_pair_bytes: u64::MAX };
    let gs = inputs.gaussians()?;
    let pool = pool()?;
    let g = py.detach(|| pool.install(|| splat_core::backward(&gs, &st.cameras, &settings, state, &upstream)));
    Ok((
        to_array(py, g.means, &[b, n, 3])?,
        to_array(py, g.quats, &[b, n, 4])?,
        to_array(py, g.scales, &[b, n, 3])?,
        to_array(py, g.opacities, &[b, n])?,
        to_array(py, g.features, &[b, n, c])?,
    ))
}

/// Gradients of a loss with respect to means, quats, scales, opacities and features, given
/// its gradients with respect to `forward`'s three outputs.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn backward<'py>(
    py: Python<'py>,
    state: &RasterState,
    means: &Bound<'py, PyAny>,
    quats: &Bound<'py, PyAny>,
    scales: &Bound<'py, PyAny>,
    opacities: &Bound<'py, PyAny>,
    features: &Bound<'py, PyAny>,
    grad_features: &Bound<'py, PyAny>,
    grad_alpha: &Bound<'py, PyAny>,
    grad_depth: &Bound<'py, PyAny>,
) -> PyResult<Grads<'py>> {
    let args = [means, quats, scales, opacities, features];
    let grads = [grad_features, grad_alpha, grad_depth];
    match &state.data {
        StateData::F32(s) => backward_typed::<f32>(py, state, s, args, grads),
        StateData::F64(s) => backward_typed::<f64>(py, state, s, args, grads),
    }
}

#[pymodule]
fn _splat(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(forward, m)?)?;
    m.add_function(wrap_pyfunction!(backward, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_class::<RasterState>()?;
    m.add("RenderTooLarge", render_too_large(m.py())?)?;
    m.add("TILE_SIZE", splat_core::TILE)?;
    m.add("ALPHA_MIN", splat_core::ALPHA_MIN)?;
    m.add("ALPHA_MAX", splat_core::ALPHA_MAX)?;
    m.add("T_MIN", splat_core::T_MIN)?;
    Ok(())
}
