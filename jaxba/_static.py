"""Static settings are plain Python values.

Settings marked static (solver tolerances, iteration limits) are hashed into JAX's compilation
caches. A traced or array value given there is accepted by equinox with a warning, and then every
later solve of the process fails ("static arguments should be comparable using __eq__") until it
restarts; so the settings classes refuse such values when they are constructed.
"""


def require_python_numbers(module, integers: dict, floats: tuple) -> None:
    """Raise `TypeError` unless the fields named in `integers` are Python ints and those in
    `floats` Python ints or floats (``bool`` is neither)."""
    name = type(module).__name__
    for field in integers:
        value = getattr(module, field)
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name}.{field} must be a Python int (it is static), got "
                            f"{type(value).__name__} {value!r}.")
    for field in floats:
        value = getattr(module, field)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{name}.{field} must be a Python float (it is static: pass a number, "
                            f"not a traced or array value), got {type(value).__name__}.")
