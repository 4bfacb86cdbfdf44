"""Reading a recorded CSV without trusting it: the one guard of the calibration data files (a
regular file of at most a size, UTF-8 CSV, one cell per header column), refusing with the
reader's own error class, naming the file (and the data row) and the fix."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class DataFile:
    """How one kind of data file is refused: ``label`` precedes the path, ``fix`` follows a
    refusal of the file, ``too_big`` follows "more than the N MiB", ``row`` names a data row
    and ``row_fix`` says how to repair one of the wrong length."""

    error: type[ValueError]
    label: str
    fix: str
    max_bytes: int
    too_big: str
    row: str
    row_fix: str

    @contextmanager
    def reader(self, path: Path) -> Iterator[Iterator[list[str]]]:
        """The file's CSV records; every failure to read (inside the body too) is :attr:`error`."""
        name = f"{self.label}{path}"
        try:
            if path.is_dir():
                raise self.error(f"{name} is a directory{self.fix}")
            if path.exists() and not path.is_file():
                raise self.error(f"{name} is not a regular file (a device or pipe){self.fix}")
            if (size := path.stat().st_size) > self.max_bytes:
                raise self.error(
                    f"{name} has {size / 2**20:.0f} MiB, more than the"
                    f" {self.max_bytes // 2**20} MiB {self.too_big}"
                )
            with open(path, newline="", encoding="utf-8-sig") as handle:
                yield csv.reader(handle)
        except FileNotFoundError:
            raise self.error(f"{name} does not exist{self.fix}") from None
        except UnicodeDecodeError as error:
            raise self.error(
                f"cannot read {name}: not UTF-8 text (byte {error.start}){self.fix}"
            ) from None
        except csv.Error as error:
            raise self.error(f"cannot read {name}: not a CSV file ({error}){self.fix}") from None
        except OSError as error:
            raise self.error(f"cannot read {name}: {error.strerror or error}") from None

    def check_row(self, path: Path, row: int, record: list[str], columns: int) -> None:
        """Refuse data row ``row`` (1-based; header: line 1) unless it has ``columns`` cells."""
        if len(record) != columns:
            what = "is empty" if not record else f"has {len(record)} cells"
            raise self.error(
                f"{path}: {self.row} {row} (line {row + 1}) {what}; the header has"
                f" {columns} columns. Fix: {self.row_fix}"
            )
