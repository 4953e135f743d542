"""The compiled dump parser (cgpost._parse, used by cgpost.read): every number
comes out bit for bit as Python's float() reads it (correctly rounded), at any
place of the buffer, through any fallback, with every error naming its line.

The inputs are generated: random bit patterns over the whole float64 range
and random decimal strings (up to 19 digits, exponents -330..310: halfway
cases and the table's ends), printed in the formats LAMMPS users choose
(%g, %.6g, %.15g, %.17g, %e, fixed)."""
import gzip

import numpy as np
import pytest

from cgpost import _parse as P
from cgpost import read
from cgpost.read import DumpError, read_frames

FORMATS = ("%.17g", "%.16g", "%.15g", "%.6g", "%g", "%.12e", "%20.15g", "%.3f", "%.19g", "%+.10E")


def _random_doubles(rng, n):
    bits = rng.integers(0, 2**64, size=n, dtype=np.uint64, endpoint=False)
    x = bits.view(np.float64)
    return x[np.isfinite(x)]


def _parse_column(strings):
    """The compiled parser on one column of rows, Python's float() on the rows it leaves."""
    text = ("\n".join(strings) + "\n").encode()
    buf = np.frombuffer(text, np.uint8)
    out = np.zeros((len(strings), 1))
    row, pos, slow = 0, 0, 0
    while True:
        code, pos, done = P.parse_rows(buf, pos, len(strings) - row, 1, out, row)
        row += done
        if code == P.DONE:
            return out[:, 0], slow
        assert code == P.SLOW  # the buffer holds every row: never MORE
        nl = text.index(b"\n", pos)
        out[row, 0] = float(text[pos:nl])
        pos, row, slow = nl + 1, row + 1, slow + 1


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_number_is_read_as_float_reads_it(fmt):
    rng = np.random.default_rng(hash(fmt) % 2**32)
    x = np.concatenate([_random_doubles(rng, 20000),
                        rng.normal(size=20000) * 10.0 ** rng.integers(-15, 15, size=20000)])
    strings = [(fmt % v).strip() for v in x]
    got, slow = _parse_column(strings)
    ref = np.array([float(s) for s in strings])
    bad = np.flatnonzero(got.view(np.uint64) != ref.view(np.uint64))
    assert bad.size == 0, [(strings[i], got[i], ref[i]) for i in bad[:5]]
    if fmt != "%.3f":  # fixed notation of huge values has > 19 digits: those go to Python
        assert slow < 0.01 * len(strings)  # subnormals only: the compiled path does the rest


def test_random_decimal_strings_round_correctly():
    # up to 19 significant digits at every decimal exponent of the table, signs, zeros, halfway cases
    rng = np.random.default_rng(12)
    strings = []
    for _ in range(60000):
        nd = int(rng.integers(1, 20))
        digits = "".join(rng.choice(list("0123456789"), nd))
        point = int(rng.integers(0, nd + 1))
        sign = rng.choice(["", "-", "+"])
        strings.append(f"{sign}{digits[:point]}.{digits[point:]}e{int(rng.integers(-330, 311))}"
                       if point < nd else f"{sign}{digits}e{int(rng.integers(-330, 311))}")
    halfway = [str(2**53 + 1), str(2**54 + 2), "9007199254740993", "1e23", "8.98846567431158e307",
               "2.2250738585072014e-308", "2.2250738585072011e-308", "4.9e-324", "1.7976931348623157e308",
               "1.7976931348623159e308", "-0", "-0.0", "0e99", "1e-400", "7.2057594037927933e16",
               "1234567890123456789", "12345678901234567890", ".5", "5.", "00000000000000000000000001.5",
               "0.000000000000000000000000000000000001234567890123456789"]
    strings += halfway
    got, _ = _parse_column(strings)
    ref = np.array([float(s) for s in strings])
    bad = np.flatnonzero(got.view(np.uint64) != ref.view(np.uint64))
    assert bad.size == 0, [(strings[i], got[i], ref[i]) for i in bad[:5]]


def _dump(path, frames, fmt="%.17g"):
    with (gzip.open(path, "wt") if str(path).endswith(".gz") else open(path, "w")) as f:
        for t, data in frames:
            f.write(f"ITEM: TIMESTEP\n{t}\nITEM: NUMBER OF ATOMS\n{len(data)}\nITEM: BOX BOUNDS pp pp ff\n"
                    "0 10\n0 10\n0 10\nITEM: ATOMS id type x y z vx\n")
            for k, row in enumerate(data):
                f.write(f"{k + 1} 1 " + " ".join(fmt % v for v in row) + " \n")  # dump local pads rows


def _frames(rng, n_frames=4):
    out = []
    for t in range(n_frames):
        n = int(rng.integers(0, 300))
        out.append((t * 100, rng.normal(size=(n, 4)) * 10.0 ** rng.integers(-8, 8, size=(n, 4))))
    return out


@pytest.mark.parametrize("gz", [False, True])
def test_chunk_boundaries_anywhere_change_nothing(tmp_path, monkeypatch, gz):
    # the buffer ends inside numbers, rows and headers: frames, lines and offsets as with one big chunk
    rng = np.random.default_rng(3)
    frames = _frames(rng)
    path = tmp_path / ("a.dump.gz" if gz else "a.dump")
    _dump(path, frames)
    whole = list(read_frames(path))
    for chunk in [1, 2, 7, 64] + list(rng.integers(3, 5000, size=6)):
        monkeypatch.setattr(read._Counting, "CHUNK", int(chunk))
        monkeypatch.setattr(read._Counting, "FIRST_ROWS", int(rng.integers(1, 400)))  # the array grows
        got = list(read_frames(path))
        assert len(got) == len(frames)
        for a, b, (t, data) in zip(got, whole, frames):
            assert (a.timestep, a.line, a.offset, a.start_line) == (b.timestep, b.line, b.offset, b.start_line) == \
                (t, b.line, b.offset, b.start_line)
            np.testing.assert_array_equal(a.data[:, 2:], data)
            np.testing.assert_array_equal(a.data, b.data)
        # an index of frames: reading from a frame's offset gives the same frames
        again = list(read_frames(path, start=(whole[2].offset, whole[2].start_line)))
        np.testing.assert_array_equal(again[0].data, whole[2].data)
        skipped = list(read_frames(path, keep=lambda t: t % 200 == 0))
        assert [f.data is None for f in skipped] == [t % 200 != 0 for t, _ in frames]


def test_rows_left_to_python_give_the_same_numbers(tmp_path, monkeypatch):
    # every row through the fallback (as the compiled parser leaves a row it does not take)
    rng = np.random.default_rng(4)
    path = tmp_path / "a.dump"
    _dump(path, _frames(rng))
    fast = [f.data for f in read_frames(path)]

    import types

    slow = types.SimpleNamespace(**{k: v for k, v in vars(P).items() if not k.startswith("__")})
    slow.parse_rows = lambda buf, pos, rows, ncol, out, row0: (P.SLOW, pos, 0)
    monkeypatch.setattr(read, "_PARSER", slow)
    slow = [f.data for f in read_frames(path)]
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)


def _bad_tokens(rng):
    return ["1.2.3", "abc", "1e", "--1", "1,5", "0x10", "1_000", "e5", ".", "+", "1e5.5", "nan(1)", "∞"]


def test_a_bad_number_anywhere_names_its_line(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    frames = [(0, rng.normal(size=(50, 4))), (10, rng.normal(size=(80, 4)))]
    path = tmp_path / "a.dump"
    _dump(path, frames)
    lines = path.read_text().splitlines(keepends=True)
    data_lines = [i for i, line in enumerate(lines) if line[:1].isdigit() and len(line.split()) == 6]
    for chunk in (5, 1 << 22):
        monkeypatch.setattr(read._Counting, "CHUNK", chunk)
        for token in _bad_tokens(rng):
            i = int(rng.choice(data_lines))
            words = lines[i].split()
            words[int(rng.integers(0, 6))] = token
            bad = lines[:i] + [" ".join(words) + "\n"] + lines[i + 1:]
            (tmp_path / "b.dump").write_text("".join(bad))
            with pytest.raises(DumpError) as err:
                list(read_frames(tmp_path / "b.dump"))
            assert str(err.value).startswith(f"{tmp_path / 'b.dump'}:{i + 1}: timestep "), str(err.value)
            assert "not a number" in str(err.value)
        # a row with a value too many or too few
        for keep, extra in ((6, ["7"]), (5, [])):
            i = int(rng.choice(data_lines))
            words = lines[i].split()[:keep] + extra
            bad = lines[:i] + [" ".join(words) + "\n"] + lines[i + 1:]
            (tmp_path / "b.dump").write_text("".join(bad))
            with pytest.raises(DumpError, match=f"b.dump:{i + 1}: timestep .*: {len(words)} values, header names 6"):
                list(read_frames(tmp_path / "b.dump"))


def test_nan_inf_and_overflow_are_named_non_finite(tmp_path):
    rng = np.random.default_rng(6)
    frames = [(0, rng.normal(size=(20, 4)))]
    path = tmp_path / "a.dump"
    _dump(path, frames)
    lines = path.read_text().splitlines(keepends=True)
    for token in ("nan", "-inf", "Infinity", "1e400", "-2e308"):
        words = lines[15].split()
        words[3] = token
        bad = lines[:15] + [" ".join(words) + "\n"] + lines[16:]
        (tmp_path / "b.dump").write_text("".join(bad))
        with pytest.raises(DumpError, match="b.dump:16: timestep 0: non-finite value in column 'y'"):
            list(read_frames(tmp_path / "b.dump"))


def test_a_cut_anywhere_is_a_truncation_with_the_rows_present(tmp_path, monkeypatch):
    # a file cut at any byte of a frame's rows: the rows complete before the cut are counted,
    # whatever the chunk size, and a garbled row before the cut does not hide the cut
    rng = np.random.default_rng(7)
    frames = [(0, rng.normal(size=(30, 4))), (10, rng.normal(size=(30, 4)))]
    path = tmp_path / "a.dump"
    _dump(path, frames)
    text = path.read_bytes()
    second = text.index(b"ITEM: TIMESTEP\n10")
    rows_start = text.index(b"\n", text.index(b"ITEM: ATOMS", second)) + 1
    for cut in rng.integers(rows_start + 1, len(text) - 1, size=25):
        complete = text[rows_start:cut].count(b"\n")
        (tmp_path / "c.dump").write_bytes(text[:cut])
        for chunk in (3, 1 << 22):
            monkeypatch.setattr(read._Counting, "CHUNK", chunk)
            seen = []
            got = list(read_frames(tmp_path / "c.dump", on_truncated=seen.append))
            assert [f.timestep for f in got] == [0] and len(seen) == 1
            assert f"{complete} of 30 rows present" in seen[0].what
    garbled = text[:rows_start] + b"1 1 x y z w\n" + text[rows_start:rows_start + 200]
    (tmp_path / "d.dump").write_bytes(garbled)
    seen = []
    list(read_frames(tmp_path / "d.dump", on_truncated=seen.append))
    assert len(seen) == 1 and "rows present" in seen[0].what


def test_skipping_lines_counts_every_newline_at_any_offset():
    # eight bytes at a time, with bytes that only look like a newline in some bits (0x0b, 0x8a)
    rng = np.random.default_rng(8)
    alphabet = np.frombuffer(b"\n\n 0123456789.e-\x0b\x8a\xff\x00", np.uint8)
    for _ in range(400):
        n = int(rng.integers(0, 200))
        buf = rng.choice(alphabet, n).astype(np.uint8)
        for _ in range(5):
            pos, lines = int(rng.integers(0, n + 1)), int(rng.integers(0, 40))
            newlines = pos + np.flatnonzero(buf[pos:] == 10)
            want = ((pos, 0) if lines == 0 else (int(newlines[lines - 1]) + 1, lines) if lines <= newlines.size
                    else (n, newlines.size))
            assert P.skip_lines(buf, pos, lines) == want


@pytest.mark.parametrize("gz", [False, True])
def test_a_row_count_no_file_can_hold_is_a_truncation_not_an_allocation(tmp_path, gz):
    # a corrupt NUMBER OF ATOMS (up to 2^63 - 1) allocates what the rows found need, not what it claims
    for n in (5, 10**9, 10**12, 2**63 - 1):
        path = tmp_path / ("h.dump.gz" if gz else "h.dump")
        text = (f"ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n"
                "ITEM: ATOMS id type x y z\n1 1 0.5 0.5 0.5\n2 1 0.25 0.5 0.5\n")
        with (gzip.open(path, "wt") if gz else open(path, "w")) as f:
            f.write(text)
        with pytest.raises(DumpError, match=f"h.dump(.gz)?:11: timestep 0: the file ends inside the frame, 2 of {n} rows"):
            list(read_frames(path))


def _reference_rows(lines, ncol):
    """What the reader must do with a frame's rows, in plain Python: per row, the count of
    whitespace-separated words, each a decimal number (read by float()) — or the first error."""
    out = []
    for k, line in enumerate(lines):
        words = line.split()
        if len(words) != ncol:
            return k, f"{len(words)} values, header names {ncol} columns"
        for w in words:
            if not read._NUMBER.fullmatch(w):
                return k, f"not a number: {w.decode(errors='replace')!r}"
        out.append([float(w) for w in words])
    return None, out


def _random_row(rng, ncol):
    fmts = ("%.17g", "%.6g", "%g", "%.12e", "%+.3E", "%.0f", "%d")
    seps = (b" ", b" ", b" ", b"  ", b"\t", b" \t ")
    words = []
    for _ in range(ncol + (int(rng.integers(-1, 2)) if rng.random() < 0.004 else 0)):
        fmt = fmts[int(rng.integers(len(fmts)))]
        v = rng.normal() * 10.0 ** int(rng.integers(-30, 30))
        word = (fmt % (int(v) if fmt == "%d" else v)).encode()
        if rng.random() < 0.002:  # a junk byte anywhere, as a corrupted file has (ASCII or not)
            at = int(rng.integers(0, len(word) + 1))
            word = word[:at] + bytes([int(rng.choice([0, 9, 11, 12, 44, 46, 95, 101, 120, 0x80, 0xfa, 0xff]))]) + word[at:]
        words.append(word)
    lead = b" " if rng.random() < 0.1 else b""
    tail = rng.choice([b"", b" ", b"\r"])
    return lead + seps[int(rng.integers(len(seps)))].join(words) + tail + b"\n"


def test_the_reader_agrees_with_plain_python_on_generated_rows(tmp_path, monkeypatch):
    """Any frame of generated rows — numbers in seven formats, runs of digits across the parser's
    eight-byte steps, junk bytes (NUL, tab, vertical tab, form feed, ',', '.', '_', 'e', 'x', 0x80,
    0xfa, 0xff), a value too many or too few, tabs, CR, leading blanks — gives bit for bit the
    numbers a plain-Python reader gives, or the error it finds first, on the same line."""
    rng = np.random.default_rng(9)
    for trial in range(150):
        ncol = int(rng.integers(1, 9))
        lines = [_random_row(rng, ncol) for _ in range(int(rng.integers(1, 120)))]
        head = (f"ITEM: TIMESTEP\n5\nITEM: NUMBER OF ENTRIES\n{len(lines)}\nITEM: BOX BOUNDS pp pp pp\n0 1\n0 1\n0 1\n"
                f"ITEM: ENTRIES {' '.join(f'c{k}' for k in range(ncol))}\n").encode()
        path = tmp_path / f"t{trial}.dump"
        path.write_bytes(head + b"".join(lines))
        monkeypatch.setattr(read._Counting, "CHUNK", int(rng.choice([7, 61, 1 << 22])))
        bad, want = _reference_rows(lines, ncol)
        if bad is None:
            want = np.array(want, np.float64).reshape(len(lines), ncol)
            if not np.isfinite(want).all():  # the reader refuses non-finite values (overflow: 1e400)
                with pytest.raises(DumpError, match="non-finite"):
                    list(read_frames(path))
                continue
            (frame,) = list(read_frames(path))
            assert frame.data.view(np.uint64).tolist() == want.view(np.uint64).tolist()
        else:
            with pytest.raises(DumpError) as err:
                list(read_frames(path))
            assert str(err.value) == f"{path}:{10 + bad}: timestep 5: {want}"


def _reference_check(data, columns):
    """The frame checks as numpy did them before the compiled check: (row, message) or None."""
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        return int(row), f"non-finite value in column '{columns[col]}'"
    for k, name in enumerate(columns):
        col = data[:, k]
        if name in ("id", "type", "id1", "id2", "patom1", "patom2", "mol"):
            rows, what = np.flatnonzero((col != np.round(col)) | (np.abs(col) > 2.0 ** 53)), "is not an integer"
        elif name == "mass":
            rows, what = np.flatnonzero(~(col > 0)), "is not positive"
        elif name in ("radius", "diameter"):
            rows, what = np.flatnonzero(col < 0), "is negative"
        else:
            continue
        if rows.size:
            return int(rows[0]), f"{name} {col[rows[0]]:.17g} {what}"
    return None


def test_the_frame_checks_find_what_numpy_finds():
    # generated frames with rare impossible values of every kind, anywhere
    rng = np.random.default_rng(10)
    names = ("id", "type", "x", "mass", "radius", "diameter", "mol", "vx", "id1")
    specials = (np.nan, np.inf, -np.inf, 0.0, -0.0, -1e-300, 0.5, 2.0**53, 2.0**53 + 2, -3.0, 1e300)
    for _ in range(300):
        columns = tuple(rng.choice(names, size=int(rng.integers(1, 7))))
        n = int(rng.integers(1, 50))
        data = np.where(np.array([c in ("x", "vx") for c in columns]), rng.normal(size=(n, len(columns))),
                        rng.integers(1, 100, size=(n, len(columns))).astype(float))
        for _ in range(int(rng.integers(0, 3))):
            data[int(rng.integers(n)), int(rng.integers(len(columns)))] = rng.choice(specials)
        want = _reference_check(data, columns)
        if want is None:
            read._check_values(data, columns, "f", 10, 0)
        else:
            with pytest.raises(DumpError) as err:
                read._check_values(data, columns, "f", 10, 0)
            assert str(err.value) == f"f:{10 + want[0]}: timestep 0: {want[1]}"
