"""`describe()`: the machine this process's JAX computations run on, as results files record it."""

import os
import platform

import jax


def describe() -> dict:
    """{"backend": jax's default backend, "device": its first device's kind (e.g. "NVIDIA H100 80GB HBM3", "cpu"),
    "n_devices", "host", "cpu_count", "label": the device kind, with the core count on a CPU ("cpu (2 cores)")}."""
    first = jax.devices()[0]
    kind = str(getattr(first, "device_kind", first))
    backend = jax.default_backend()
    return {"backend": backend, "device": kind, "n_devices": jax.device_count(), "host": platform.node(),
            "cpu_count": os.cpu_count(), "label": f"{kind} ({os.cpu_count()} cores)" if backend == "cpu" else kind}
