"""mjx_octo: batched MJX simulation, Brax SAC teacher and Octo finetuning in JAX."""

from mjx_octo import compat as _compat

_compat.configure_cpu_xla()
_compat.install()

__version__ = "0.1.0"
