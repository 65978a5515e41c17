"""``margsuit estimate IN.csv -o OUT.csv [--filter NAME]``: one sensor's CSV through a filter.

Reads ``time_s,gx,gy,gz,ax,ay,az,mx,my,mz`` (header row; mag columns may be empty, then the row
is 6-axis) and writes ``time_s,qw,qx,qy,qz`` (q_E_S), one row per input row; rows with NaN or
empty gyro/accelerometer give NaN. The sample intervals come from ``time_s``. A progress bar
shows on a terminal; the output is written under ``OUT.csv.partial`` (opened before the filter
runs, so an unwritable output fails at once) and renamed into place at the end: a failed or
interrupted run (Ctrl-C: exit 130) leaves no partial file and an existing OUT.csv untouched.
"""

from __future__ import annotations

import array
import csv
import math
import os
from pathlib import Path
from typing import IO

import numpy as np
from margsuit.estimator import make_bank
from margsuit.server.recording.csvtext import format_rows, parse_file

from margsuit.errors import UserError

INPUT_COLUMNS = ("time_s", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")
OUTPUT_COLUMNS = ("time_s", "qw", "qx", "qy", "qz")
PARTIAL_SUFFIX = ".partial"
WRITE_BLOCK = 65536  # rows formatted at once (bounds the text held in memory)


def read_samples(path: Path) -> np.ndarray:
    """The input as an (N, 10) float array, NaN for empty cells; UserError naming the bad line."""
    fast = _read_plain(path)
    if fast is not None:
        return fast
    try:
        handle = open(path, newline="", encoding="utf-8")
    except OSError as error:
        raise UserError(f"cannot read {path}: {error.strerror}") from None
    rows = array.array("d")  # flat, 8 bytes a value (a list of float lists took ~6x the file size)
    last_time = -math.inf
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader, None)
            if header is None:
                raise UserError(f"{path} is empty; expected the header {','.join(INPUT_COLUMNS)}")
            names = [cell.strip() for cell in header]
            if names != list(INPUT_COLUMNS):
                raise UserError(f"{path}, line 1: header is {','.join(names)!r}, expected {','.join(INPUT_COLUMNS)}")
            for cells in reader:
                line = reader.line_num
                if not cells or all(not cell.strip() for cell in cells):
                    continue
                if len(cells) != len(INPUT_COLUMNS):
                    raise UserError(f"{path}, line {line}: {len(cells)} fields, expected {len(INPUT_COLUMNS)}")
                values = []
                for name, cell in zip(INPUT_COLUMNS, cells):
                    cell = cell.strip()
                    if not cell:
                        if name == "time_s":
                            raise UserError(f"{path}, line {line}: time_s is empty")
                        values.append(math.nan)
                        continue
                    try:
                        values.append(float(cell))
                    except ValueError:
                        raise UserError(f"{path}, line {line}: {name} is {cell!r}, not a number") from None
                if not math.isfinite(values[0]):
                    raise UserError(f"{path}, line {line}: time_s is {cells[0].strip()!r}, not a finite time")
                if values[0] < last_time:
                    raise UserError(f"{path}, line {line}: time_s {values[0]} goes back from {last_time}")
                last_time = values[0]
                rows.extend(values)
        except csv.Error as error:
            raise UserError(f"{path}, line {reader.line_num}: {error}") from None
        except UnicodeDecodeError:
            raise UserError(f"{path} is not a UTF-8 text file") from None
    return np.frombuffer(rows, dtype=float).reshape(-1, len(INPUT_COLUMNS))


def _read_plain(path: Path) -> np.ndarray | None:
    """The whole table at once when every cell is a plain number and the times go forward; None
    otherwise (empty magnetometer cells, a bad line: the line-by-line reader handles and names it)."""
    try:
        with open(path, encoding="utf-8") as handle:
            header = handle.readline()
    except (OSError, UnicodeDecodeError):
        return None
    if [cell.strip() for cell in header.split(",")] != list(INPUT_COLUMNS):
        return None
    rows = parse_file(path, len(INPUT_COLUMNS))
    if rows is None or rows.shape[0] == 0:
        return None
    time_s = rows[:, 0]
    if not np.isfinite(time_s).all() or np.count_nonzero(np.diff(time_s) < 0):
        return None
    return rows


def check_output(input_path: Path, output: Path) -> None:
    """UserError when OUT.csv would overwrite IN.csv or cannot be a file."""
    same = output.resolve() == input_path.resolve()
    if not same and output.exists() and input_path.exists():
        try:
            same = os.path.samefile(output, input_path)
        except OSError:
            pass
    if same:
        raise UserError(f"-o {output} is the input file; give another name (it would overwrite the recording)")
    if output.is_dir():
        raise UserError(f"cannot write {output}: it is a folder; give a file name")


def open_partial(output: Path) -> IO[str]:
    partial = output.with_name(output.name + PARTIAL_SUFFIX)
    try:
        return open(partial, "w", newline="", encoding="utf-8")  # noqa: SIM115 - closed by main()
    except OSError as error:
        raise UserError(f"cannot write {output}: {error.strerror}") from None


def estimate_rows(name: str, samples: np.ndarray, show_progress: bool | None = None) -> np.ndarray:
    """q_E_S (N, 4) of every row, as ``estimate_recording`` gives it, with a progress bar."""
    from tqdm import tqdm

    count = samples.shape[0]
    time_s = samples[:, 0]
    dt = np.diff(time_s, prepend=time_s[:1]) if count else np.zeros(0)
    mag = samples[:, 7:10]
    mag_valid = np.isfinite(mag).all(axis=1)
    bank = make_bank(name, 1)
    q = np.full((count, 4), np.nan)
    index = np.zeros(1, dtype=np.intp)
    disable = True if show_progress is False else None  # None: shown only on a terminal
    with tqdm(total=count, unit=" rows", desc=f"estimate {name}", disable=disable, mininterval=0.5) as bar:
        step = max(1, min(10000, count // 100))
        for i in range(count):
            q[i : i + 1] = bank.update(
                index, samples[i : i + 1, 1:4], samples[i : i + 1, 4:7], mag[i : i + 1], dt[i : i + 1], mag_valid[i : i + 1]
            )[0]
            if (i + 1) % step == 0:
                bar.update(step)
        bar.update(count - bar.n)
    return q


def write_orientations(handle: IO[str], time_s: np.ndarray, q: np.ndarray) -> None:
    """time_s to the nanosecond, q to 1e-12 (its float rounding is ~1e-16), NaN as ``nan``."""
    handle.write(",".join(OUTPUT_COLUMNS) + "\n")
    for begin in range(0, time_s.shape[0], WRITE_BLOCK):
        block = slice(begin, begin + WRITE_BLOCK)
        handle.write(format_rows([time_s[block], *q[block].T], [9, 12, 12, 12, 12]).decode("ascii"))
