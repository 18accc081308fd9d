"""Study results streamed to Parquet part files, resumable, merged into Parquet and CSV."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from mpc_casadi.studies.spec import PARAMETERS

_ARROW = {
    "float64": pa.float64(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "string": pa.string(),
}
_PY = {float: pa.float64(), int: pa.int64(), bool: pa.bool_(), str: pa.string()}


def result_schema(param_keys: Iterable[str], metric_columns: Mapping[str, str]) -> pa.Schema:
    """Arrow schema of a study's rows: ids, parameters, error, metrics."""
    fields = [pa.field("case_id", pa.string()), pa.field("case_seed", pa.int64())]
    fields += [pa.field(k, _PY[PARAMETERS[k]]) for k in sorted(param_keys)]
    fields += [pa.field("error", pa.string()), pa.field("traceback", pa.string())]
    fields += [pa.field(k, _ARROW[v]) for k, v in metric_columns.items()]
    return pa.schema(fields)


class ResultStore:
    """A folder of results: ``parts/part-NNNNNN.parquet`` written as cases finish.

    Each part is written to a temporary name and renamed, so an interrupted study leaves only
    complete parts; :meth:`done_ids` lists the cases already written, which a resumed study
    skips. :meth:`finalize` merges the parts into ``results.parquet`` and ``summary.csv``.
    """

    def __init__(self, out_dir: str | Path, schema: pa.Schema) -> None:
        self.out = Path(out_dir)
        self.parts = self.out / "parts"
        self.parts.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self._next = len(list(self.parts.glob("part-*.parquet")))

    def done_ids(self) -> set[str]:
        """Case ids present in the parts written so far."""
        ids: set[str] = set()
        for part in sorted(self.parts.glob("part-*.parquet")):
            ids.update(pq.read_table(part, columns=["case_id"]).column(0).to_pylist())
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
        parts = sorted(self.parts.glob("part-*.parquet"))
        if not parts:
            return self.schema.empty_table()
        table = pa.concat_tables(
            [pq.read_table(p).cast(self.schema) for p in parts], promote_options="none"
        )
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


def _clean(value: Any, kind: pa.DataType) -> Any:
    """NumPy scalars to Python; NaN stays NaN for floats."""
    if value is None:
        return None
    if hasattr(value, "item"):
        value = value.item()
    if kind == pa.string() and not isinstance(value, str):
        return str(value)
    return value
