"""The pipeline stages, one module per Make target, with config profiles and artifact I/O.

Importing the package pins the numerical libraries' CPU code paths (PINNED_ENV) before numpy or
torch load, so that a machine with wider vector units (AVX-512) runs the AVX2 kernels this
project's results were made with (docs/reproducibility.md). A value already in the environment
is kept.
"""

import os

PINNED_ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "OPENBLAS_CORETYPE": "Haswell",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}
"""torch's own kernels, numpy's OpenBLAS kernels and oneDNN's at the AVX2 level. On the 2-core
AMD EPYC (AVX2) the results were made on, each gives the bytes of the unpinned run (the smoke
chain's digests, reproduction/smoke.json). MKL is left to choose: its AVX2 branch
(MKL_CBWR=AVX2) flies that machine's own flights differently, docs/reproducibility.md."""

for _key, _value in PINNED_ENV.items():
    os.environ.setdefault(_key, _value)
