"""Constants shared by the compiled loops and their Python callers, in a module that does not
import numba (the callers run on the ahead-of-time module of :mod:`cgpost._aot` without it)."""

#: return codes of :func:`cgpost._parse.parse_rows`
DONE = 0  # every row asked for is parsed
MORE = 1  # the buffer ends inside a row: more text is needed (or the file is cut)
SLOW = 2  # this row needs Python: a number the fast path does not take, or a wrong count

#: what :func:`cgpost._parse.check_values` asks of a column
ANY, INTEGER, POSITIVE, NON_NEGATIVE = 0, 1, 2, 3
#: what it reports beyond those: a value that is not finite
NOT_FINITE = 4

#: Gaussian weights need the resolved length |v| of a path at least this many cutoffs c: the weight is
#: the kernel's peak times √2w·√π/2·(erf(b) − erf(a))/|v|, erf to 4.5e-16 absolute, so its error is below
#: 1.13e-15·w/|v| ≤ 2.3e-14·w/c of the peak; shorter paths (rare: contacts nearly along an averaged
#: axis) take the generic loop (:func:`cgpost._loops.paths`), whose erfc differences and quadrature
#: keep their relative accuracy
plane_min_alpha = 0.05
#: :func:`cgpost._loops.plane_paths` takes a path cut into pieces whole, in runs of at most this many
#: pieces (128 cutoffs along an axis at most): its buffers hold a run's capsule, not a whole ray's
#: (10^7 pieces: gigabytes)
whole_run = 64

#: points whose windows start at the same grid point, from which the depth profile's loop
#: (:func:`cgpost._loops.profile`) sums them through one matrix product (BLAS) instead of a
#: multiply-add per (point, grid point, column): the short column loops of the latter cost more in
#: setting up than in adding (and spelt out, 15–18 % slower at 10⁴ particles); fewer points never
#: call BLAS
group_from = 24
