"""Host (NumPy) arrays onto the device without compiling an XLA program per shape.

jax 0.10's ``jnp.asarray(numpy_array)`` lifts the array through an eager ``stage`` primitive,
and an eager primitive is one compiled XLA program per new shape and dtype: about 20 ms each on
CPU. Building a problem converts a dozen index and data arrays, so every problem of a new size
paid 0.1-0.3 s of compilations before its solve (4.5 s over the 45 calls of
``bench/incremental.py``), and a test suite of small problems paid it for every test.

``jax.device_put`` compiles nothing. On CPU it may keep using the NumPy buffer itself (zero-copy
for an aligned array) or read it only when the asynchronous transfer runs, and ``may_alias=False``
does not prevent either for NumPy input in jax 0.10; a caller's later write to its own array
could then reach the device array. It is given a private copy instead, which no one else writes.
"""

import jax
import jax.numpy as jnp
import numpy as np


def device_array(x, dtype=None):
    """``jnp.asarray(x, dtype)``, without a compilation for a NumPy array.

    Anything else goes through ``jnp.asarray``: JAX arrays (no copy), tracers (staged), and
    Python scalars, which must stay weakly typed so that they do not promote float32 data."""
    if isinstance(x, np.ndarray):
        return jax.device_put(np.array(x, dtype=dtype, copy=True))
    return jnp.asarray(x, dtype)
