"""cgpost: continuum fields from DEM simulations, correct up to the boundary.

Implements the coarse-graining of Weinhart, Thornton, Luding & Bokhove (2012),
"From discrete particles to continuum fields near a boundary", Granular
Matter 14:289–294.  Equation numbers in docstrings are the paper's.

The names below are imported at first use (PEP 562), so that ``import
cgpost`` and ``cgpost --version`` start in a few tens of milliseconds: the
engine's scipy, the reader's numba, the writer's h5py, MDAnalysis,
matplotlib and tqdm are imported by the modules that use them, when they do.
"""
from importlib import import_module

__version__ = "0.1.0"

#: public name -> the module that defines it
_WHERE = {
    "TimeAverage": "average",
    "CoarseGrain": "coarse_grain", "LammpsSource": "coarse_grain", "Results": "coarse_grain",
    "iter_snapshots": "coarse_grain",
    "DumpSource": "pipeline",
    "Box": "box",
    "boundary_mask": "classify", "classify_contacts": "classify",
    "FIELDS": "fields", "CoarseGrainer": "fields", "Fields": "fields",
    "Grid": "grid",
    "Gaussian": "kernels", "Heaviside": "kernels", "Lucy": "kernels", "make_kernel": "kernels",
    "WALL": "snapshot", "Contacts": "snapshot", "Snapshot": "snapshot",
    "SingularStressError": "weights", "path_weights": "weights",
}
_SUBMODULES = ("analysis", "dumps")

def open(path):  # noqa: A001 - cgpost.open(path), as xarray.open_dataset
    """cgpost's HDF5 output as an ``xarray.Dataset`` (see :func:`cgpost.conventions.open_dataset`)."""
    from .conventions import open_dataset

    return open_dataset(path)

__all__ = [
    "Box", "Grid", "Gaussian", "Lucy", "Heaviside", "make_kernel", "Snapshot", "Contacts", "WALL",
    "CoarseGrainer", "Fields", "FIELDS", "TimeAverage", "boundary_mask", "classify_contacts",
    "SingularStressError", "path_weights", "analysis", "dumps", "__version__",
    "CoarseGrain", "DumpSource", "LammpsSource", "Results", "iter_snapshots", "open", "DaskBackend",
]


def __getattr__(name):
    if name in _WHERE:
        value = getattr(import_module(f".{_WHERE[name]}", __name__), name)
    elif name in _SUBMODULES:
        value = import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
