"""Reading a ``.rrd`` back with rerun's own CLI (``rerun rrd print``), for the logger's tests."""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Chunk:
    entity: str
    rows: int
    columns: list[str]  # "Archetype:field" data columns
    static: bool  # no index (time) column
    text: str  # the printed block (-vv: headers; -vvv: data too)


def read_chunks(path: Path, verbosity: str = "-vv") -> list[Chunk]:
    printed = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "print", verbosity, str(path)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    chunks = []
    for block in re.split(r"(?m)^(?=Chunk\()", printed):
        header = re.match(r"Chunk\(\S+\) with (\d+) rows \([^)]*\) - (\S+)", block)
        if not header:
            continue
        columns = sorted(set(re.findall(r"component: (\w+:\w+)", block)))
        chunks.append(Chunk(header.group(2), int(header.group(1)), columns, "kind: index" not in block, block))
    return chunks


def chunks_of(chunks: list[Chunk], entity: str, column: str | None = None) -> list[Chunk]:
    return [c for c in chunks if c.entity == entity and (column is None or column in c.columns)]
