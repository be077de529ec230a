"""Device names: what resolve_device accepts, and the error for a device that is not there."""

import pytest
import warp as wp

from cortexwarp.device import available_devices, resolve_device
from cortexwarp.errors import CortexwarpError


def test_names_resolve_to_warp_aliases():
    assert resolve_device("cpu") == "cpu"
    default = resolve_device(None)
    assert default == ("cuda:0" if wp.is_cuda_available() else "cpu")
    if wp.is_cuda_available():
        assert resolve_device("cuda") == "cuda:0"


def test_every_available_device_resolves_to_itself():
    # The list the sweep planner and the benchmarks use is the one the resolver checks against.
    devices = available_devices()
    assert devices[0] == "cpu" and len(devices) == 1 + len(wp.get_cuda_devices())
    assert devices[1:] == [f"cuda:{i}" for i in range(len(devices) - 1)]
    assert [resolve_device(d) for d in devices] == devices
    assert resolve_device(None) == (devices[1] if len(devices) > 1 else "cpu")


@pytest.mark.parametrize("name", ["gpu", "cuda:99", "CPU"])
def test_unknown_device_names_the_valid_ones(name):
    with pytest.raises(CortexwarpError, match=r"valid: cpu") as caught:
        resolve_device(name)
    assert repr(name) in str(caught.value)
