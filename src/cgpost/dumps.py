"""From dump frames to :class:`~cgpost.snapshot.Snapshot` objects.

Atom frames (``dump custom``) give ids, types, positions (``x y z``, scaled
``xs ys zs`` or unwrapped ``xu yu zu``), and where present velocities, forces,
masses and radii (or diameters).  Contact frames (``dump local``) give the two
ids and the force on the first from the second, as named columns (``id1 id2
fnx fny fnz ftx fty ftz``, or ``fx fy fz`` for the total force; optionally
``dx dy dz`` = x(id1) − x(id2) and ``cx cy cz`` = contact point), renamed from
raw LAMMPS names with a column map, or laid out as LIGGGHTS's
``compute pair/gran/local`` / ``wall/gran/local`` write them.  Wall contacts
also come from LAMMPS ``dump custom`` frames of the per-atom arrays of
``fix wall/gran ... contacts`` (columns ``f_ID[1]`` … ``f_ID[8]``).
"""
from __future__ import annotations

import re

import numpy as np

from .read import DumpError, Frame
from .snapshot import WALL, Contacts, Snapshot, first_duplicate_id, ids_fit_a_table

_POSITIONS = (("x", "y", "z"), ("xu", "yu", "zu"), ("xs", "ys", "zs"), ("xsu", "ysu", "zsu"))

#: LIGGGHTS-PUBLIC 3.x compute pair/gran/local and wall/gran/local: the
#: keyword groups, in the fixed order in which the compute writes them
#: (compute_pair_gran_local.cpp, init_cpgl/add_pair/add_wall_*).  With no
#: keywords the compute writes pos vel id force torque history contactArea.
#: ``force`` is the force on the first particle from the second (pair styles
#: pass ``i_forces.delta_F``, which they add to atom i, to ``add_pair``) and,
#: for walls, the force on the particle (``add_wall_2``).
LIGGGHTS_ORDER = ("pos", "vel", "id", "force", "force_normal", "force_tangential", "torque", "history",
                  "contactArea", "delta", "heatFlux")
LIGGGHTS_DEFAULT = ("pos", "vel", "id", "force", "torque", "history", "contactArea")
_LIGGGHTS_NAMES = {
    False: {"pos": ["x1", "y1", "z1", "x2", "y2", "z2"], "vel": ["vx1", "vy1", "vz1", "vx2", "vy2", "vz2"],
            "id": ["id1", "id2", "periodic"]},
    True: {"pos": ["cx", "cy", "cz", "px", "py", "pz"], "vel": ["vwx", "vwy", "vwz", "vpx", "vpy", "vpz"],
           "id": ["mesh", "triangle", "id1"]},
}
_COMMON = {"force": ["fx", "fy", "fz"], "force_normal": ["fnx", "fny", "fnz"],
           "force_tangential": ["ftx", "fty", "ftz"], "torque": ["tqx", "tqy", "tqz"],
           "contactArea": ["area"], "delta": ["delta"], "heatFlux": ["heatflux"]}


def liggghts_columns(keywords=None, history=3, wall=False):
    """Column names of a LIGGGHTS pair/gran/local (or wall/gran/local) dump.

    ``keywords``: the compute's keywords as a string or list (None = its
    default set); ``history``: number of history values per contact (3 for
    tangential spring history)."""
    if isinstance(keywords, str):
        keywords = keywords.replace(",", " ").split()
    keywords = LIGGGHTS_DEFAULT if not keywords else tuple(keywords)
    unknown = [k for k in keywords if k not in LIGGGHTS_ORDER]
    if unknown:
        raise ValueError(f"unknown LIGGGHTS keyword(s) {', '.join(unknown)}; known: {', '.join(LIGGGHTS_ORDER)}")
    names = []
    for k in LIGGGHTS_ORDER:
        if k not in keywords:
            continue
        if k == "history":
            names += [f"history{i + 1}" for i in range(history)]
        else:
            names += _LIGGGHTS_NAMES[wall].get(k) or _COMMON[k]
    return names


def parse_column_map(text):
    """``"id1=c_pp[1],fnx=c_pl[1]"`` -> {"c_pp[1]": "id1", "c_pl[1]": "fnx"} (raw -> ours)."""
    mapping = {}
    if not text:
        return mapping
    for item in text.split(","):
        if "=" not in item:
            raise ValueError(f"column map entry {item!r} is not NAME=RAW")
        ours, raw = (s.strip() for s in item.split("=", 1))
        mapping[raw] = ours
    return mapping


def atoms_snapshot(frame: Frame, *, dimension=3, boundary_types=(), boundary_ids=None, density=None) -> Snapshot:
    """Build a Snapshot (without contacts) from an atoms frame."""
    where = f"{frame.row_line(0) - 1}"
    for need in ("id", "type"):
        if need not in frame.columns:
            raise DumpError(frame.path, where, f"timestep {frame.timestep}: no '{need}' column "
                                               f"(columns: {' '.join(frame.columns)})")
    cols = next((c for c in _POSITIONS if frame.has(*c)), None)
    if cols is None:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: no positions (need x y z, xu yu zu "
                                           f"or xs ys zs; columns: {' '.join(frame.columns)})")
    pos = frame.columns_of(*cols)
    if cols[0].startswith("xs"):
        pos = frame.lo + pos * (frame.hi - frame.lo)
    ids = frame.column("id").astype(np.int64)
    dup = first_duplicate_id(ids)
    if dup is not None:
        row = int(np.flatnonzero(ids == dup)[1])
        raise DumpError(frame.path, frame.row_line(row), f"timestep {frame.timestep}: atom id {dup} appears twice")
    types = frame.column("type").astype(np.int64)
    vel = frame.columns_of("vx", "vy", "vz") if frame.has("vx", "vy", "vz") else None
    force = frame.columns_of("fx", "fy", "fz") if frame.has("fx", "fy", "fz") else None
    radius = None
    if frame.has("radius"):
        radius = frame.column("radius")
    elif frame.has("diameter"):
        radius = frame.column("diameter") / 2.0
    if frame.has("mass"):
        mass = frame.column("mass")
    elif density is not None and radius is not None:
        mass = density * 4.0 / 3.0 * np.pi * radius**3
    else:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: no 'mass' column; add mass to the dump "
                                           f"or give a particle density with radius/diameter")
    # the types as int64 first, as np.isin was given them: a type beyond int64 raises OverflowError here
    # (one line, exit 2), as it did, and is not compared as a Python int (equal to no type: no boundary)
    wanted = np.asarray(list(boundary_types), np.int64)
    boundary = np.zeros(ids.size, bool)
    if wanted.size <= 8:  # a comparison a type: np.isin's set-up costs more on a frame
        for t in wanted.tolist():
            boundary |= types == t
    else:
        boundary = np.isin(types, wanted)
    if boundary_ids is not None:
        boundary |= isin_ids(ids, boundary_ids)
    try:
        box = frame.box(dimension)
    except ValueError as err:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: {err}") from None
    # every array has its dtype and shape by construction, and the ids were checked above: only the
    # finiteness is left to check (Snapshot() would search for duplicate ids a second time)
    return Snapshot.trusted(box, ids, pos, mass, np.zeros((ids.size, 3)) if vel is None else vel, radii=radius,
                            types=types, forces=force, boundary=boundary, timestep=frame.timestep)


def isin_ids(ids, among):
    """np.isin(ids, among) for int64 atom ids: by a table where ``among`` fits one
    (:func:`~cgpost.snapshot.ids_fit_a_table`: LAMMPS's ids 1..N), a tenth of np.isin's time."""
    among = np.asarray(among, np.int64)
    if ids.size == 0 or not ids_fit_a_table(among):
        return np.isin(ids, among)
    top = int(among.max())
    table = np.zeros(top + 2, bool)  # table[top + 1]: every id outside 0..top
    table[among] = True
    return table[np.where((ids >= 0) & (ids <= top), ids, top + 1)]


def contacts_from_frame(frame: Frame, column_map=None, layout=None, wall=False) -> Contacts:
    """Contacts from a ``dump local`` frame.

    ``column_map`` renames raw columns (raw -> ours); ``layout`` gives our
    names by position (LIGGGHTS) instead of the header's; ``wall`` marks a
    LIGGGHTS wall/gran/local frame (every row is a wall contact)."""
    if layout is not None:
        if len(layout) != len(frame.columns):
            raise DumpError(frame.path, frame.line - 1, f"timestep {frame.timestep}: {len(frame.columns)} columns, "
                                                       f"the LIGGGHTS layout has {len(layout)} ({' '.join(layout)})")
        names = list(layout)
    else:
        names = [column_map.get(c, c) if column_map else c for c in frame.columns]
    col = {n: k for k, n in enumerate(names)}

    def get(*keys):
        return np.ascontiguousarray(frame.data.take([col[k] for k in keys], axis=1))  # a copy, (M, len(keys))

    def has(*keys):
        return all(k in col for k in keys)

    need = ["id1"] if wall else ["id1", "id2"]
    missing = [k for k in need if k not in col]
    if not (has("fnx", "fny", "fnz") or has("fx", "fy", "fz")):
        missing.append("fnx fny fnz (or fx fy fz)")
    if has("fnx", "fny", "fnz") and not has("fx", "fy", "fz") and not has("ftx", "fty", "ftz"):
        missing.append("ftx fty ftz")
    if wall and not has("cx", "cy", "cz"):
        missing.append("cx cy cz (LIGGGHTS keyword pos)")
    if missing:
        raise DumpError(frame.path, frame.line - 1, f"timestep {frame.timestep}: contact columns missing: "
                                                   f"{', '.join(missing)} (columns: {' '.join(frame.columns)})")
    if has("fx", "fy", "fz"):
        force = get("fx", "fy", "fz")
    else:
        force = get("fnx", "fny", "fnz") + get("ftx", "fty", "ftz")
    id1 = frame.data[:, col["id1"]].astype(np.int64)
    id2 = np.full(id1.size, WALL, np.int64) if wall else frame.data[:, col["id2"]].astype(np.int64)
    branch = get("dx", "dy", "dz") if has("dx", "dy", "dz") else None
    point = get("cx", "cy", "cz") if has("cx", "cy", "cz") else None
    return Contacts(id1, id2, force, branch=branch, point=point)


def wall_array_contacts(ids, values, checked=True) -> Contacts:
    """Wall contacts from the per-atom array of a LAMMPS ``fix wall/gran`` or
    ``fix wall/gran/region`` with the ``contacts`` keyword.

    Parameters
    ----------
    ids : ndarray of int, shape (N,)
        Atom ids of the rows.
    values : ndarray, shape (N, 8)
        The fix's 8 columns: contact flag (0 = no contact), force on the
        particle from the wall (fx fy fz) [force], contact point (x y z)
        [length], particle radius.  Column meanings as the fixes write them
        (checked on data, see docs/LAMMPS-NOTES.md).

    Rows with flag 0 are dropped.  Each row becomes a wall contact
    (``id2 = WALL``) at its contact point, the force the particle receives
    (Eqs. 20b and 21 take the force on the flow particle).  ``checked``
    False: not checked (:meth:`Contacts.unchecked`), for a caller that checks
    the contacts it joins them with."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    values = np.asarray(values, np.float64).reshape(ids.size, 8)
    touching = values[:, 0] != 0
    v = values[touching]
    make = Contacts if checked else Contacts.unchecked
    return make(ids[touching], np.full(v.shape[0], WALL, np.int64), v[:, 1:4].copy(), point=v[:, 4:7].copy())


_WALL_COLUMN = re.compile(r"^f_(.+)\[(\d+)\]$")


def wall_groups(columns):
    """The LAMMPS wall-fix column groups of a ``dump custom`` header.

    Returns ``({fix ID: [index of f_ID[1], …, index of f_ID[8]]}, problems)``
    in the order the groups first appear; any column order is accepted, other
    columns are ignored.  ``problems`` lists the groups that are not exactly
    ``f_ID[1]`` … ``f_ID[8]`` (e.g. ``f_w[1]`` … ``f_w[5]`` only)."""
    found = {}
    for k, name in enumerate(columns):
        m = _WALL_COLUMN.match(name)
        if m:
            found.setdefault(m.group(1), {})[int(m.group(2))] = k
    groups, problems = {}, []
    for fix, cols in found.items():
        if sorted(cols) == list(range(1, 9)):
            groups[fix] = [cols[j] for j in range(1, 9)]
        else:
            missing = [f"f_{fix}[{j}]" for j in range(1, 9) if j not in cols]
            extra = [f"f_{fix}[{j}]" for j in sorted(cols) if not 1 <= j <= 8]
            what = (f"lacks {' '.join(missing)}" if missing else "") + \
                   ("; " if missing and extra else "") + (f"has {' '.join(extra)}" if extra else "")
            problems.append(f"f_{fix}[*] {what} (a wall fix's per-atom array has 8 columns)")
    return groups, problems


def lammps_wall_contacts(frame: Frame, atom_ids=None) -> Contacts:
    """Wall contacts from a LAMMPS ``dump custom`` frame of wall-fix arrays.

    The frame needs ``id`` and one or more complete groups ``f_ID[1]`` …
    ``f_ID[8]`` (the per-atom array of ``fix ID … wall/gran … contacts`` or
    ``wall/gran/region … contacts``; ``dump custom … id f_ID[*]`` writes
    them under these names).  Each group is read by
    :func:`wall_array_contacts`; rows with flag 0 are dropped.  With
    ``atom_ids`` (the ids of the atoms frame of the same timestep), an id
    not among them is an error naming its line."""
    where = frame.line - 1
    head = f"timestep {frame.timestep}"
    if "id" not in frame.columns:
        raise DumpError(frame.path, where, f"{head}: no 'id' column in the wall dump (columns: {' '.join(frame.columns)})")
    groups, problems = wall_groups(frame.columns)
    if problems:
        raise DumpError(frame.path, where, f"{head}: {problems[0]}")
    if not groups:
        raise DumpError(frame.path, where, f"{head}: no wall-fix columns f_ID[1] ... f_ID[8] (dump custom ... id "
                                           f"f_ID[*] of a fix wall/gran ... contacts; columns: {' '.join(frame.columns)})")
    ids = frame.column("id").astype(np.int64)
    if atom_ids is not None:
        bad = np.flatnonzero(~isin_ids(ids, atom_ids))
        if bad.size:
            raise DumpError(frame.path, frame.row_line(int(bad[0])),
                            f"{head}: atom id {int(ids[bad[0]])} is not in the atoms frame")
    return concat_contacts([wall_array_contacts(ids, frame.data[:, cols]) for cols in groups.values()],
                           checked=False)  # each part checked


def concat_contacts(parts, checked=True):
    """The contacts of ``parts`` (Contacts or None) one after the other; not
    checked again if ``checked`` is False (parts that were)."""
    parts = [p for p in parts if p is not None]
    if len(parts) == 1:
        return parts[0]
    id1 = np.concatenate([p.id1 for p in parts])
    id2 = np.concatenate([p.id2 for p in parts])
    force = np.concatenate([p.force for p in parts])
    point = None
    if any(p.point is not None for p in parts):
        point = np.concatenate([p.point if p.point is not None else np.full((len(p), 3), np.nan) for p in parts])
    branch = None
    if all(p.branch is not None for p in parts):
        branch = np.concatenate([p.branch for p in parts])
    return (Contacts if checked else Contacts.unchecked)(id1, id2, force, branch=branch, point=point)
