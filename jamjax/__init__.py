"""jamjax: differentiable jamming of granular materials (Martin & Cooper, Soft Matter 2025).

float64 is enabled globally at import: the kinetic-energy stop of the paper's protocol sits near the
float64 round-off floor of positions, and the calibration solves to 1e-6. Individual scenes can
still run in float32 (``Scene(dtype="float32")``); see README "Numerics".
"""
import jax as _jax

_jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
