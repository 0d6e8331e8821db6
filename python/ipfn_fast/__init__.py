"""ipfn_fast: IterativePFN point-cloud denoising with a fast Rust core."""
from ipfn_fast import _core

__version__ = _core.__version__
