"""Every argument of qsgf.rasterize rejects bad input with an error naming it."""

import numpy as np
import pytest
import torch

from qsgf import _splat, rasterize, set_num_threads


def good(B=2, N=5, C=3, dtype=torch.float32):
    return dict(
        means=torch.rand(B, N, 3, dtype=dtype) + torch.tensor([0, 0, 2.0], dtype=dtype),
        quats=torch.rand(B, N, 4, dtype=dtype),
        scales=torch.rand(B, N, 3, dtype=dtype) * 0.1,
        opacities=torch.rand(B, N, dtype=dtype),
        features=torch.rand(B, N, C, dtype=dtype),
        viewmats=torch.eye(4).expand(B, 4, 4).clone(),
        Ks=torch.tensor([[10.0, 0, 5], [0, 10, 5], [0, 0, 1]]).expand(B, 3, 3).clone(),
        width=10,
        height=8,
    )


def call(**changes):
    args = good()
    args.update(changes)
    return rasterize(**args)


def test_good_input_renders():
    out = call()
    assert out.features.shape == (2, 8, 10, 3) and out.alpha.shape == (2, 8, 10) and out.depth.shape == (2, 8, 10)


@pytest.mark.parametrize(
    "name, value",
    [
        ("means", torch.rand(2, 5, 2)),
        ("means", torch.rand(5, 3)),
        ("quats", torch.rand(2, 5, 3)),
        ("quats", torch.rand(2, 4, 4)),
        ("scales", torch.rand(2, 5)),
        ("opacities", torch.rand(2, 5, 1)),
        ("opacities", torch.rand(1, 5)),
        ("features", torch.rand(2, 5)),
        ("features", torch.rand(2, 5, 0)),
        ("viewmats", torch.eye(4).expand(3, 4, 4)),
        ("viewmats", torch.eye(3).expand(2, 3, 3)),
        ("Ks", torch.eye(3).expand(1, 3, 3)),
        ("Ks", torch.eye(4).expand(2, 4, 4)),
    ],
)
def test_bad_shape_names_argument(name, value):
    with pytest.raises(ValueError, match=name):
        call(**{name: value})


@pytest.mark.parametrize("name", ["quats", "scales", "opacities", "features"])
def test_dtype_mismatch_names_argument(name):
    args = good()
    with pytest.raises(TypeError, match=name):
        call(**{name: args[name].double()})


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "features", "viewmats", "Ks"])
def test_non_tensor_names_argument(name):
    with pytest.raises(TypeError, match=name):
        call(**{name: good()[name].numpy()})


def test_integer_dtypes_rejected():
    with pytest.raises(TypeError, match="means"):
        call(**{k: v.int() if isinstance(v, torch.Tensor) and k not in ("viewmats", "Ks") else v for k, v in good().items()})
    with pytest.raises(TypeError, match="viewmats"):
        call(viewmats=torch.eye(4, dtype=torch.int64).expand(2, 4, 4))


def test_non_finite_cameras_rejected():
    vm = good()["viewmats"]
    vm[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"viewmats\[1\]"):
        call(viewmats=vm)
    ks = good()["Ks"]
    ks[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"Ks\[0\]"):
        call(Ks=ks)


def test_malformed_cameras_rejected():
    vm = good()["viewmats"]
    vm[0, 3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        call(viewmats=vm)
    ks = good()["Ks"]
    ks[1, 0, 1] = 0.5  # skew
    with pytest.raises(ValueError, match=r"Ks\[1\]"):
        call(Ks=ks)
    ks = good()["Ks"]
    ks[0, 1, 1] = -3.0
    with pytest.raises(ValueError, match=r"Ks\[0\]"):
        call(Ks=ks)


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "features"])
def test_non_finite_gaussians_rejected(name):
    t = good()[name].clone()
    t.view(-1)[3] = float("nan")
    with pytest.raises(ValueError, match=f"{name} holds NaN"):
        call(**{name: t})


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("name", ["means", "scales", "opacities", "features"])
def test_a_bad_value_anywhere_in_a_large_array_is_found(name, bad, dtype):
    """The extension checks values in blocks of 1024: one bad value in the last block, in a
    middle one or at the very end is found."""
    for index in (1500, -1025, -1):
        args = good(N=2000, dtype=dtype)
        args[name].view(-1)[index] = bad
        with pytest.raises(ValueError, match=f"{name} holds NaN"):
            rasterize(**args)
    args = good(N=2000, dtype=dtype)
    args["scales"].view(-1)[-1] = -1e-30
    with pytest.raises(ValueError, match="scales must be >= 0"):
        rasterize(**args)


def test_negative_scales_and_opacities_outside_unit_interval_rejected():
    scales = good()["scales"].clone()
    scales[0, 1, 2] = -0.01
    with pytest.raises(ValueError, match="scales must be >= 0"):
        call(scales=scales)
    for bad in (-0.1, 1.5):
        opacities = good()["opacities"].clone()
        opacities[1, 0] = bad
        with pytest.raises(ValueError, match=r"opacities must lie in \[0, 1\]"):
            call(opacities=opacities)


def test_values_of_tensors_off_the_cpu_are_checked_before_they_leave_python():
    # CPU inputs are checked by the extension as it borrows them (the tests above); CUDA
    # inputs go to gsplat, which checks nothing, so rasterize checks them itself.
    from qsgf.render import _check_values

    _check_values(good())
    for name, index, bad, message in (
        ("features", 5, float("inf"), "features holds NaN"),
        ("scales", 2, -0.5, "scales must be >= 0"),
        ("opacities", 1, 1.01, r"opacities must lie in \[0, 1\]"),
    ):
        args = good()
        args[name].view(-1)[index] = bad
        with pytest.raises(ValueError, match=message):
            _check_values(args)


@pytest.mark.parametrize("width, height, batch", [(100_000, 100_000, 1), (2**40, 1, 1), (4096, 4096, 64)])
def test_sizes_over_the_limit_are_refused_before_allocating(width, height, batch):
    """The process would abort (100000^2: ~40 GB) or the core panic (2^40): a ValueError instead."""
    args = good(B=batch)
    with pytest.raises(ValueError, match="width.*height|width x height"):
        rasterize(**{**args, "width": width, "height": height})


def test_work_lists_over_the_limit_are_refused_before_allocating():
    """10 000 Gaussians each covering a 2048^2 image: 164M tile-Gaussian pairs, ~16 GiB of work
    lists (at about 100 bytes a pair) - a MemoryError naming the pairs, before anything is
    allocated; the same scene at 256^2 renders."""
    n = 10_000
    args = good(B=1, N=n, C=1)
    args.update(
        means=torch.zeros(1, n, 3) + torch.tensor([0.0, 0.0, 2.0]),
        scales=torch.full((1, n, 3), 50.0),
        opacities=torch.full((1, n), 0.5),
        Ks=torch.tensor([[[1024.0, 0, 1024], [0, 1024.0, 1024], [0, 0, 1]]]),
        width=2048,
        height=2048,
    )
    with pytest.raises(MemoryError, match=r"image 0 needs 163840000 tile-Gaussian pairs, over the \d+ one image"):
        rasterize(**args)
    small = {**args, "width": 256, "height": 256, "Ks": torch.tensor([[[128.0, 0, 128], [0, 128.0, 128], [0, 0, 1]]])}
    small.update(means=small["means"][:, :100], quats=small["quats"][:, :100], scales=small["scales"][:, :100])
    small.update(opacities=small["opacities"][:, :100], features=small["features"][:, :100])
    assert rasterize(**small).alpha.shape == (1, 256, 256)


@pytest.mark.parametrize("name, value", [("width", 0), ("height", -2), ("width", 3.5), ("height", True)])
def test_bad_image_size(name, value):
    with pytest.raises(ValueError, match=name):
        call(**{name: value})


@pytest.mark.parametrize("name, value", [("near", 0.0), ("near", float("nan")), ("eps2d", -1.0), ("eps2d", float("inf"))])
def test_bad_settings(name, value):
    with pytest.raises(ValueError, match=name):
        call(**{name: value})


def test_bad_background():
    with pytest.raises(ValueError, match="background"):
        call(background=[0.0, 1.0])
    with pytest.raises(ValueError, match="background"):
        call(background=[0.0, float("nan"), 1.0])


def test_devices_must_agree():
    if not torch.backends.mps.is_available() and not torch.cuda.is_available():
        args = good()
        args["means"] = args["means"].to("meta")
        with pytest.raises(ValueError, match="device"):
            rasterize(**args)


def test_extension_validates_contiguity_directly():
    args = good(dtype=torch.float64)
    arrays = [args[k].numpy() for k in ("means", "quats", "scales", "opacities", "features")]
    arrays[0] = np.asfortranarray(arrays[0])
    with pytest.raises(ValueError, match="means"):
        _splat.forward(*arrays, args["viewmats"].double().numpy(), args["Ks"].double().numpy(), 10, 8)


def test_backward_rejects_mismatched_inputs():
    args = good(dtype=torch.float64)
    arrays = [args[k].numpy() for k in ("means", "quats", "scales", "opacities", "features")]
    f, a, d, state = _splat.forward(*arrays, args["viewmats"].double().numpy(), args["Ks"].double().numpy(), 10, 8)
    small = good(N=4, dtype=torch.float64)
    with pytest.raises(ValueError, match="state"):
        _splat.backward(state, *[small[k].numpy() for k in ("means", "quats", "scales", "opacities", "features")], f, a, d)
    with pytest.raises(ValueError, match="grad_alpha"):
        _splat.backward(state, *arrays, f, a[:, :4], d)
    with pytest.raises(TypeError, match="grad_depth"):
        _splat.backward(state, *arrays, f, a, d.astype(np.float32))


def test_set_num_threads_rejects_zero():
    with pytest.raises(ValueError, match="n must be"):
        set_num_threads(0)
