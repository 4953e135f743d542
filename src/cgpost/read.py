"""Reading LAMMPS and LIGGGHTS dump files, frame by frame, exactly.

``dump custom`` (atoms) and ``dump local`` (contacts) files, plain or gzip,
are streamed through one buffer of a few MB: memory is that of one frame's
array.  Numbers are parsed to float64 as printed, correctly rounded (the
compiled parser of :mod:`cgpost._parse`, bit for bit Python's ``float()``), in
the dump's own coordinates — no shift to the box origin, no float32.

Every problem is reported as a :class:`DumpError` whose message starts with
``FILE:LINE:`` (or ``FILE: timestep T:``) and says what is wrong.
"""
from __future__ import annotations

import gzip
import io
import os
import re
import zlib
from dataclasses import dataclass

import numpy as np

from .box import Box


class DumpError(ValueError):
    """A problem in an input file; ``str()`` is a one-line message naming the place."""

    def __init__(self, path, where, message):
        self.path = os.fspath(path)
        self.where = where
        self.message = message
        super().__init__(f"{self.path}:{where}: {message}" if where != "" else f"{self.path}: {message}")

    @classmethod
    def relay(cls, text: str) -> "DumpError":
        """Rebuild an error from its message (e.g. sent back by a worker process)."""
        err = cls.__new__(cls)
        ValueError.__init__(err, text)
        err.path, err.where, err.message = "", "", text
        return err


@dataclass
class Frame:
    """One frame of a dump: header and the numeric table."""

    path: str
    timestep: int
    lo: np.ndarray  # (3,)
    hi: np.ndarray  # (3,)
    flags: tuple  # per axis boundary flags, e.g. ("pp", "pp", "fm")
    columns: tuple
    data: np.ndarray  # (n, len(columns)) float64
    line: int  # 1-based line number of the first data row
    item: str = "ATOMS"  # "ATOMS" (dump custom) or "ENTRIES" (dump local), from the header
    #: where reading this frame starts: byte offset in the (uncompressed) text and its 1-based line,
    #: so that :func:`read_frames` can start here again (``start=(offset, start_line)``)
    offset: int = 0
    start_line: int = 1

    def column(self, name) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    def columns_of(self, *names) -> np.ndarray:
        """The columns ``names`` side by side, a C-ordered copy (n, len(names))."""
        return np.ascontiguousarray(self.data.take([self.columns.index(n) for n in names], axis=1))

    def has(self, *names) -> bool:
        return all(n in self.columns for n in names)

    def box(self, dimension: int = 3) -> Box:
        periodic = [f == "pp" for f in self.flags]
        return Box(self.lo, self.hi, periodic, dimension=dimension)

    def row_line(self, row: int) -> int:
        return self.line + int(row)


class _Corrupt(Exception):
    """A corrupt compressed stream (CRC or deflate error)."""


class _GzipRaw(io.RawIOBase):
    """A gzip stream as raw bytes that ends, instead of failing, where the
    compressed data end early (a file still being written, or cut by a crash):
    ``cut`` is then True.  A CRC or deflate error raises :class:`_Corrupt`.

    igzip (see :func:`_gzip`) stops at a cut a little before zlib does (it
    holds back the end of the last block it could decode), so at the first cut
    the stream is reopened with the standard library's gzip, which decodes
    every byte there is, and read on from the same position."""

    def __init__(self, raw, skip=0):
        opener, self._errors = _gzip()
        self._raw = raw
        self._gz = opener(fileobj=raw)
        self._exact = opener is gzip.GzipFile
        self.cut = False
        self._pos = 0  # bytes of text delivered (the BufferedReader's tell() is built on it)
        if skip:  # a gzip stream cannot seek: decompress up to the offset (cheaper than parsing it)
            self._seek(skip)
            self._pos = skip

    def _seek(self, pos):
        while True:
            try:
                self._gz.seek(pos)
                return
            except EOFError:
                if self._exact:
                    self.cut = True
                    return
                self._reopen_exact()
            except self._errors as err:
                raise _Corrupt(str(err) or type(err).__name__) from None

    def _reopen_exact(self):
        self._raw.seek(0)
        opener, self._errors = _STDLIB_GZIP
        self._gz = opener(fileobj=self._raw)
        self._exact = True

    def readable(self):
        return True

    def tell(self):
        return self._pos

    def readinto(self, b):
        if self.cut:
            return 0
        while True:
            try:
                data = self._gz.read1(len(b))
                break
            except EOFError:
                if self._exact:
                    self.cut = True
                    return 0
                self._reopen_exact()
                self._seek(self._pos)
                if self.cut:
                    return 0
            except self._errors as err:
                raise _Corrupt(str(err) or type(err).__name__) from None
        b[:len(data)] = data
        self._pos += len(data)
        return len(data)

    def close(self):
        self._gz.close()
        super().close()


class _ReadAhead(io.RawIOBase):
    """A raw stream (a :class:`_GzipRaw`) read ahead by a thread of its own: decompression
    releases the GIL, so the next megabytes are decompressed while these are parsed (the
    parser releases it too) or coarse-grained.  What the stream delivers, in order, is what
    it would deliver alone — its bytes, its end (at a cut too), its :class:`_Corrupt` — at
    most ``AHEAD`` chunks of ``CHUNK`` bytes ahead."""

    AHEAD = 4
    CHUNK = 1 << 20

    def __init__(self, source):
        import queue
        import threading

        self._source = source
        self._queue = queue.Queue(self.AHEAD)
        self._stop = threading.Event()
        self._rest = memoryview(b"")
        self._ended = False
        self._thread = threading.Thread(target=self._work, daemon=True, name="cgpost-gunzip")
        self._thread.start()

    def _put(self, item):
        import queue

        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self):
        try:
            while not self._stop.is_set():
                buf = bytearray(self.CHUNK)
                n = self._source.readinto(buf)
                if not self._put(memoryview(buf)[:n]) or not n:
                    return
        except BaseException as err:  # handed over in order, after the bytes before it
            self._put(err)

    def readable(self):
        return True

    def readinto(self, b):
        while not len(self._rest):
            if self._ended:
                return 0
            item = self._queue.get()
            if isinstance(item, BaseException):
                self._ended = True
                raise item
            if not len(item):
                self._ended = True
                return 0
            self._rest = item
        n = min(len(b), len(self._rest))
        b[:n] = self._rest[:n]
        self._rest = self._rest[n:]
        return n

    def close(self):
        import queue

        self._stop.set()
        while True:  # let a thread blocked on a full queue see the stop
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()
        self._source.close()
        super().close()


#: the standard library's gzip and the errors its corrupt streams raise
_STDLIB_GZIP = (gzip.GzipFile, (gzip.BadGzipFile, zlib.error, OSError))
_GZIP = None


def _gzip():
    """(GzipFile class, the errors a corrupt stream raises): ISA-L's igzip (isal), which
    decompresses the benchmark's dumps 3.1x faster than zlib here (atoms 0.032 s
    against 0.101 s of CPU for 19.9 MB of text), or the standard library's gzip
    without it.  Imported at the first gzip file, not with this module."""
    global _GZIP
    if _GZIP is None:
        try:
            from isal import igzip, isal_zlib

            _GZIP = (igzip.GzipFile, _STDLIB_GZIP[1] + (isal_zlib.error,))
        except ImportError:  # pragma: no cover - isal is a dependency
            _GZIP = _STDLIB_GZIP
    return _GZIP


class _Counting:
    """A dump's text through one buffer of its own: header lines one at a time,
    a frame's rows in blocks to the compiled parser, with line numbers and
    text offsets kept.

    Memory is one chunk (plus one row): a frame of any size streams through."""

    #: bytes read at a time (the compiled parser takes as many rows as the buffer holds)
    CHUNK = 1 << 22
    #: rows allocated for a frame before any is read (more as they come)
    FIRST_ROWS = 1 << 20

    def __init__(self, path, start=None):
        self.path = os.fspath(path)
        raw = open(self.path, "rb")
        self._raw = raw
        with open(self.path, "rb") as probe:
            magic = probe.read(2)
        self.compressed = magic == b"\x1f\x8b"
        offset, line = start if start is not None else (0, 1)
        if self.compressed:
            try:
                gz = _GzipRaw(raw, skip=offset)
                self._f = io.BufferedReader(gz if _SINGLE_CORE else _ReadAhead(gz), 1 << 20)
            except _Corrupt:
                raw.close()
                raise
        else:
            self._f = raw
            raw.seek(offset)
        self.lineno = line - 1
        self.size = os.path.getsize(self.path)
        # text from offset self._base on in self._buf[:self._end]; self._pos is where the next line
        # starts.  One bytearray, refilled in place (readinto): no copy of each chunk
        self._buf = bytearray(self.CHUNK)
        self._end = 0
        self._pos = 0
        self._base = offset
        self._eof = False

    def _fill(self) -> bool:
        """Drop what was read, read the next chunk after the rest; False at the end of the text."""
        if self._eof:
            return False
        rest = self._end - self._pos
        if rest >= len(self._buf) // 2:  # a line (or row block) longer than half the buffer: grow it
            self._buf = self._buf[self._pos:self._end] + bytearray(len(self._buf))
        else:
            self._buf[:rest] = self._buf[self._pos:self._end]
        self._base += self._pos
        self._pos = 0
        self._end = rest
        with memoryview(self._buf) as view:
            got = self._f.readinto(view[rest:])
        if not got:
            self._eof = True
            return False
        self._end = rest + got
        return True

    def _bytes(self):
        """The buffered text as a uint8 array (a view: valid until the next _fill)."""
        return np.frombuffer(self._buf, np.uint8, self._end)

    def readline(self):
        while True:
            i = self._buf.find(b"\n", self._pos, self._end)
            if i >= 0:
                line = bytes(self._buf[self._pos:i + 1])
                self._pos = i + 1
                self.lineno += 1
                return line
            if not self._fill():
                line = bytes(self._buf[self._pos:self._end])
                self._pos = self._end
                if line:
                    self.lineno += 1
                return line

    def skiplines(self, n):
        """Skip n lines; returns (how many, whether the last one was complete)."""
        P = _parser()
        k = 0
        while k < n:
            pos, got = P.skip_lines(self._bytes(), self._pos, n - k)
            self._pos = pos
            k += got
            self.lineno += got
            if k < n and not self._fill():
                break
        if k < n and self._pos < self._end:  # a last line without its newline
            self._pos = self._end
            return k + 1, False
        return k, True

    def rows(self, n, columns, path, first, timestep):
        """The next n rows as an (n, len(columns)) float64 array, parsed as printed.

        Raises _Truncated where the text ends first, DumpError for a row that is
        not ncol numbers (after checking that the frame is complete, so that a
        cut frame is a truncation whatever its last line holds)."""
        ncol = len(columns)
        # the header's row count is a claim, not a size: the array grows (doubling) as rows are
        # found, so a corrupt count (10^12) is a truncation, not an allocation of terabytes
        out = np.empty((min(n, self.FIRST_ROWS), ncol))
        if n == 0:
            return out
        P = _parser()
        row = 0
        while row < n:
            if row == out.shape[0]:
                out = np.concatenate([out, np.empty((min(n, 2 * row) - row, ncol))])
            code, pos, done = P.parse_rows(self._bytes(), self._pos, out.shape[0] - row, ncol, out, row)
            self._pos = pos
            row += done
            self.lineno += done
            if code == P.DONE:
                continue
            if code == P.MORE:
                if not self._fill():
                    partial = self._pos < self._end
                    raise _Truncated.inside_frame(self.lineno + partial, timestep, row, n)
                continue
            line = self.readline()  # the row the compiled parser leaves to Python
            if not line.endswith(b"\n"):
                raise _Truncated.inside_frame(self.lineno, timestep, row, n)
            try:
                out[row] = _python_row(line, ncol, path, first + row, timestep)
            except DumpError:
                self._check_complete(n - row - 1, row + 1, n, timestep)
                raise
            row += 1
        return out

    def _check_complete(self, left, have, n, timestep):
        """Raise _Truncated if fewer than ``left`` complete lines follow (without consuming them)."""
        P = _parser()
        pos, k = self._pos, 0
        while True:
            pos, got = P.skip_lines(self._bytes(), pos, left - k)
            k += got
            if k >= left:
                return
            base = self._pos
            if not self._fill():
                break
            pos -= base  # _fill dropped the text before self._pos
        partial = pos < self._end
        raise _Truncated.inside_frame(self.lineno + k + partial, timestep, have + k, n)

    def position(self) -> int:
        return self._raw.tell()

    def offset(self) -> int:
        """Bytes of text read so far (uncompressed), where the next line starts."""
        return self._base + self._pos

    def close(self):
        self._f.close()
        self._raw.close()


class _Truncated(Exception):
    """The file ends inside a frame (internal: turned into a warning or an error)."""

    def __init__(self, line, what):
        self.line = line
        self.what = what

    @classmethod
    def inside_frame(cls, line, timestep, present, n):
        """The file ends inside a frame's rows, ``present`` of its ``n`` complete."""
        return cls(line, f"timestep {timestep}: the file ends inside the frame, {present} of {n} rows present")


@dataclass
class Truncation:
    """Where a dump ends inside a frame: a crashed or still running simulation."""

    path: str
    line: int  # the line at which the incomplete frame starts
    last_timestep: int | None  # the last complete frame's timestep (None: no complete frame)
    what: str

    def message(self) -> str:
        last = ("no complete frame" if self.last_timestep is None else
                f"read up to timestep {self.last_timestep}, its last complete frame")
        return f"{self.path}:{self.line}: {self.what} (truncated or still being written): {last}"


#: integer-valued columns (LAMMPS ids and types)
_INTEGER_COLUMNS = ("id", "type", "id1", "id2", "patom1", "patom2", "mol")


def read_frames(path, keep=None, on_progress=None, on_truncated=None, until=None, start=None):
    """Yield the frames of a LAMMPS dump (custom or local), one at a time.

    Parameters
    ----------
    path : str or PathLike
        Plain or gzip-compressed dump file.
    keep : callable(timestep) -> bool, optional
        Frames for which it returns False are skipped without parsing their
        numbers (their ``data`` is None).
    on_progress : callable(bytes_read, total_bytes), optional
    on_truncated : callable(Truncation), optional
        Where the file ends inside a frame (a crashed or still running
        simulation: rows missing, a last line without its newline, a gzip
        stream that stops early), this is called and the frames end; without
        it that is a DumpError.
    until : int, optional
        Stop after the frame with this timestep (a file that is still being
        written is read no further than an earlier scan saw).
    start : (offset, line), optional
        Start at this frame's ``(Frame.offset, Frame.start_line)`` from an
        earlier pass (an index of frames: a worker reads only its frames).
        Plain files seek there; gzip files decompress up to it.

    Raises
    ------
    DumpError
        Malformed header, truncated frame (without ``on_truncated``), a
        timestep that does not increase, unparsable, non-finite or impossible
        number (an id or type that is not an integer, a mass <= 0, a negative
        radius), corrupt compressed stream.
    """
    try:
        f = _Counting(path, start)
    except OSError as err:
        raise DumpError(path, "", f"cannot open: {err.strerror or err}") from None
    except _Corrupt as err:
        raise DumpError(path, "", f"corrupt gzip stream ({err})") from None
    last_t = None
    try:
        while True:
            start = f.lineno + 1
            offset = f.offset()
            try:
                frame = _read_frame(f, path, keep, start, last_t)
            except _Truncated as cut:
                trunc = Truncation(os.fspath(path), start, last_t, cut.what)
                if on_truncated is None:
                    raise DumpError(path, cut.line, f"{cut.what} (truncated)") from None
                on_truncated(trunc)
                return
            except _Corrupt as err:
                raise DumpError(path, f.lineno + 1, f"corrupt gzip stream ({err})") from None
            if frame is None:
                return
            frame.offset, frame.start_line = offset, start
            last_t = frame.timestep
            if on_progress is not None:
                on_progress(f.position(), f.size)
            yield frame
            if until is not None and frame.timestep >= until:
                return
    finally:
        f.close()


def _line(f, what):
    """The next line, which must be complete: EOF or a cut line is a truncation."""
    line = f.readline()
    if not line.endswith(b"\n"):
        raise _Truncated(f.lineno + (0 if line else 1), what)
    return line


def _read_frame(f, path, keep, start, last_t):
    while True:
        line = f.readline()
        if not line:
            return None
        if line.strip():
            break
    if not line.endswith(b"\n"):
        raise _Truncated(f.lineno, "the file ends inside a frame header")
    if not line.startswith(b"ITEM: TIMESTEP"):
        raise DumpError(path, f.lineno, f"expected 'ITEM: TIMESTEP', found {_show(line)}")
    hdr = "the file ends inside a frame header"
    timestep = _int(_line(f, hdr), f, path, "timestep")
    if last_t is not None and timestep <= last_t:
        raise DumpError(path, f.lineno, f"timestep {timestep} after timestep {last_t}: "
                                        f"{'appears twice' if timestep == last_t else 'goes backwards'}")
    head = _line(f, hdr)
    if not head.startswith(b"ITEM: NUMBER OF"):
        raise _header_error(path, f, head, "ITEM: NUMBER OF ATOMS/ENTRIES", timestep)
    n = _int(_line(f, hdr), f, path, "number of rows")
    if n < 0:
        raise DumpError(path, f.lineno, f"timestep {timestep}: negative number of rows {n}")
    head = _line(f, hdr)
    if not head.startswith(b"ITEM: BOX BOUNDS"):
        raise _header_error(path, f, head, "ITEM: BOX BOUNDS", timestep)
    words = head.split()[3:]
    if any(w in (b"xy", b"xz", b"yz") for w in words):
        raise DumpError(path, f.lineno, f"timestep {timestep}: triclinic boxes are not supported")
    flags = tuple(w.decode(errors="replace") for w in words) if len(words) == 3 else ("pp", "pp", "pp")
    bounds = []
    for _ in range(3):
        b = _line(f, hdr)
        try:
            lo, hi = (float(x) for x in b.split()[:2])
        except ValueError:
            raise DumpError(path, f.lineno, f"timestep {timestep}: bad box bounds {_show(b)}") from None
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise DumpError(path, f.lineno, f"timestep {timestep}: box bounds are not finite")
        bounds.append((lo, hi))
    head = _line(f, hdr)
    if not (head.startswith(b"ITEM: ATOMS") or head.startswith(b"ITEM: ENTRIES")):
        raise _header_error(path, f, head, "ITEM: ATOMS or ITEM: ENTRIES", timestep)
    columns = tuple(w.decode(errors="replace") for w in head.split()[2:])
    first = f.lineno + 1
    if keep is not None and not keep(timestep):
        got, complete = f.skiplines(n)
        if got < n or not complete:
            raise _Truncated.inside_frame(f.lineno, timestep, got if complete else got - 1, n)
        data = None
    else:
        data = f.rows(n, columns, path, first, timestep)
        _check_values(data, columns, path, first, timestep)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    return Frame(os.fspath(path), timestep, lo, hi, flags, columns, data, first, item=head.split()[1].decode())


def _check_values(data, columns, path, first, timestep):
    """Values no simulation can produce: a non-finite value (first, in row order), then column by
    column a non-integer id or type, a mass <= 0, a negative radius (the compiled check)."""
    P = _parser()
    kinds = np.array([P.INTEGER if name in _INTEGER_COLUMNS else P.POSITIVE if name == "mass" else
                      P.NON_NEGATIVE if name in ("radius", "diameter") else P.ANY for name in columns], np.int64)
    row, col, what = P.check_values(data, kinds)
    if row < 0:
        return
    if what == P.NOT_FINITE:
        raise DumpError(path, first + int(row), f"timestep {timestep}: non-finite value in column '{columns[col]}'")
    what = {P.INTEGER: "is not an integer", P.POSITIVE: "is not positive", P.NON_NEGATIVE: "is negative"}[what]
    raise DumpError(path, first + int(row), f"timestep {timestep}: {columns[col]} {data[row, col]:.17g} {what}")


def _show(line: bytes) -> str:
    text = line.decode(errors="replace").strip()
    return repr(text[:60]) if text else "end of file"


def _header_error(path, f, head, expected, timestep):
    return DumpError(path, f.lineno, f"timestep {timestep}: expected '{expected}', found {_show(head)}")


def _int(line, f, path, what):
    try:
        value = int(line)
    except ValueError:
        raise DumpError(path, f.lineno, f"bad {what} {_show(line)}") from None
    if abs(value) >= 2 ** 63:
        raise DumpError(path, f.lineno, f"{what} {value} is out of range")
    return value


_NUMBER = re.compile(rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[+-]?(?:nan|inf|infinity)", re.IGNORECASE)


def _python_row(line, ncol, path, lineno, timestep):
    """One row by Python's float() (correctly rounded): what the compiled parser leaves —
    more than 19 significant digits, subnormal or overflowing values, nan/inf (reported
    afterwards as non-finite) — and the errors: a wrong count, a word that is no number."""
    words = line.split()
    if len(words) != ncol:
        raise DumpError(path, lineno, f"timestep {timestep}: {len(words)} values, header names {ncol} columns")
    for w in words:
        if not _NUMBER.fullmatch(w):
            raise DumpError(path, lineno, f"timestep {timestep}: not a number: {w.decode(errors='replace')!r}")
    return [float(w) for w in words]


_PARSER = None
#: one core for this process: a thread decompressing ahead would only take turns with the parser
_SINGLE_CORE = len(os.sched_getaffinity(0)) < 2 if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1) < 2


def _parser():
    """The compiled parser (:mod:`cgpost._parse`'s functions, from the ahead-of-time module of
    :mod:`cgpost._aot` where it is built) and its codes, got at the first frame parsed."""
    global _PARSER
    if _PARSER is None:
        import types

        from . import _codes, compiled

        f = compiled._functions()
        _PARSER = types.SimpleNamespace(**{k: getattr(_codes, k) for k in dir(_codes) if k.isupper()},
                                        parse_rows=f["parse_rows"], skip_lines=f["skip_lines"],
                                        check_values=f["check_values"])
    return _PARSER


