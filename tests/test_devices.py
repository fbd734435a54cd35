"""`devices.describe()`: the one description of the machine, as the runner and the suite build record it."""

import os
import platform

import jax

from stitch_jax import devices, runner


def test_describe_names_the_cpu_backend_its_device_and_the_host():
    described = devices.describe()
    assert described == {"backend": "cpu", "device": "cpu", "n_devices": jax.device_count(), "host": platform.node(),
                         "cpu_count": os.cpu_count(), "label": f"cpu ({os.cpu_count()} cores)"}
    assert runner.device() == {k: v for k, v in described.items() if k != "label"}  # results.json's "device"
