"""Test configuration: every test that touches Warp runs on every available device."""

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """A Warp device alias: "cpu" always, "cuda:0" when a CUDA GPU is present."""
    return request.param
