"""Study results streamed to Parquet part files, resumable, merged into Parquet and CSV."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

_ARROW = {
    "float64": pa.float64(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
_PY = {float: pa.float64(), int: pa.int64(), bool: pa.bool_(), str: pa.string()}


def parameter_types(cases: Iterable[Mapping[str, Any]]) -> dict[str, type]:
    """Python type of every parameter over the cases (int and float mixed: float; else str)."""
    seen: dict[str, set[type]] = {}
    for case in cases:
        for k, v in case.items():
            seen.setdefault(k, set()).add(type(v))
    out: dict[str, type] = {}
    for k, kinds in seen.items():
        if len(kinds) == 1 and next(iter(kinds)) in _PY:
            out[k] = next(iter(kinds))
        elif kinds <= {int, float}:
            out[k] = float
        else:
            out[k] = str
    return out


def result_schema(param_types: Mapping[str, type], metric_columns: Mapping[str, str]) -> pa.Schema:
    """Arrow schema of a study's rows: ids, parameters, error, metrics."""
    fields = [pa.field("case_id", pa.string()), pa.field("case_seed", pa.int64())]
    fields += [pa.field(k, _PY[param_types[k]]) for k in sorted(param_types)]
    fields += [pa.field("error", pa.string()), pa.field("traceback", pa.string())]
    fields += [pa.field(k, _ARROW[v]) for k, v in metric_columns.items()]
    return pa.schema(fields)


class ResultStore:
    """A folder of results: ``parts/part-NNNNNN.parquet`` written as cases finish.

    Each part is written to a temporary name and renamed, so an interrupted study leaves only
    complete parts; :meth:`done_ids` lists the cases already written, which a resumed study
    skips. :meth:`finalize` merges the parts into ``results.parquet`` and ``summary.csv``.
    A part that cannot be read with this study's schema (truncated, empty, not Parquet, other
    columns) is moved to ``quarantine/`` and listed in :attr:`quarantined`; its cases count as
    not done and run again.
    """

    def __init__(self, out_dir: str | Path, schema: pa.Schema) -> None:
        self.out = Path(out_dir)
        self.parts = self.out / "parts"
        self.parts.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self.quarantined: list[Path] = []
        self._tables: dict[Path, pa.Table] = {}
        self._next = 1 + max((_index(p) for p in self._part_files()), default=-1)

    def _part_files(self) -> list[Path]:
        return sorted(self.parts.glob("part-*.parquet"), key=_index)

    def _quarantine(self, part: Path, exc: BaseException) -> None:
        folder = self.out / "quarantine"
        folder.mkdir(exist_ok=True)
        target = folder / part.name
        n = 1
        while target.exists():
            target = folder / f"{part.stem}.{n}{part.suffix}"
            n += 1
        os.replace(part, target)
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        target.with_name(target.name + ".reason.txt").write_text(
            f"{type(exc).__name__}: {reason}\n"
        )
        self.quarantined.append(target)

    def _tables_read(self) -> list[pa.Table]:
        """Every readable part as a table of this schema; unreadable parts are quarantined."""
        out = []
        for part in self._part_files():
            table = self._tables.get(part)
            if table is None:
                try:
                    table = pq.read_table(part).select(self.schema.names).cast(self.schema)
                except (pa.ArrowException, OSError, KeyError, ValueError) as exc:
                    self._quarantine(part, exc)
                    continue
                self._tables[part] = table
            out.append(table)
        return out

    def done_ids(self, include_failed: bool = False) -> set[str]:
        """Case ids whose rows are written (without an error, unless ``include_failed``)."""
        ids: set[str] = set()
        for table in self._tables_read():
            cid = table.column("case_id").to_pylist()
            err = table.column("error").to_pylist()
            ids.update(c for c, e in zip(cid, err, strict=True) if include_failed or not e)
        return ids

    def write(self, rows: list[dict[str, Any]]) -> Path | None:
        """Append one part with ``rows`` (missing columns are null)."""
        if not rows:
            return None
        cols = {
            f.name: [_clean(r.get(f.name), f.type) for r in rows] for f in self.schema
        }
        table = pa.Table.from_pydict(cols, schema=self.schema)
        while True:
            path = self.parts / f"part-{self._next:06d}.parquet"
            self._next += 1
            if not path.exists():
                break
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        return path

    def read(self) -> pa.Table:
        """All rows written so far (one row per case: a re-run case keeps its last row)."""
        tables = self._tables_read()
        if not tables:
            return self.schema.empty_table()
        table = pa.concat_tables(tables, promote_options="none")
        df = table.to_pandas()
        df = df.drop_duplicates("case_id", keep="last")
        return pa.Table.from_pandas(df, schema=self.schema, preserve_index=False)

    def finalize(self, order: list[str] | None = None) -> dict[str, Path]:
        """Write ``results.parquet`` (every column) and ``summary.csv`` (without tracebacks).

        ``order``: case ids in study order (rows are sorted by it).
        """
        df = self.read().to_pandas()
        if order is not None:
            rank = {cid: i for i, cid in enumerate(order)}
            df = df.assign(_rank=df["case_id"].map(rank)).sort_values("_rank", kind="stable")
            df = df.drop(columns="_rank")
        files = {"parquet": self.out / "results.parquet", "csv": self.out / "summary.csv"}
        table = pa.Table.from_pandas(df, schema=self.schema, preserve_index=False)
        pq.write_table(table, files["parquet"])
        df.drop(columns=["traceback"]).to_csv(files["csv"], index=False)
        return files


def _index(part: Path) -> int:
    """The number of ``part-NNNNNN.parquet`` (parts sort by it: later parts win)."""
    try:
        return int(part.stem.split("-", 1)[1])
    except (IndexError, ValueError):
        return -1


def _clean(value: Any, kind: pa.DataType) -> Any:
    """NumPy scalars to Python; NaN stays NaN for floats."""
    if value is None:
        return None
    if hasattr(value, "item"):
        value = value.item()
    if kind == pa.string() and not isinstance(value, str):
        return str(value)
    if kind == pa.float64() and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
