"""Comparing two sets of fields that differ only in the order of their additions."""
import numpy as np

#: derived ratios whose denominator goes to zero where the material thins out: their rounding is the
#: sums' divided by it (relative 1e-12 at p ~ 1e-4 of its largest value), so their error times the
#: denominator is what is compared, against the largest such product (for μ: the largest |τ| = μ p)
RATIO_DENOMINATORS = {"friction_coefficient": "pressure", "inertial_number": "pressure"}


def assert_fields_close(actual, ref, rtol=0.0, atol=1e-13, names=None, what=""):
    """Each field of ``ref`` (a dict or h5 file; ``names``: only these) in ``actual`` equals it to
    ``rtol`` and to ``atol`` of the field's largest value; ratios as :data:`RATIO_DENOMINATORS` says."""
    for name in names if names is not None else list(ref):
        got, want = np.asarray(actual[name][()], np.float64), np.asarray(ref[name][()], np.float64)
        den = RATIO_DENOMINATORS.get(name)
        if den is not None and den in ref:
            d = np.abs(np.asarray(ref[den][()]))
            got, want = got * d, want * d
        np.testing.assert_allclose(got, want, rtol=rtol, atol=atol * max(float(np.abs(want).max(initial=0)), 1e-300),
                                   err_msg=f"{what} {name}".strip())
