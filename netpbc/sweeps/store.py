"""The output directory of a resumable sweep: ``DIR/manifest.json`` (the problem hash) and one
Parquet file per chunk, each written atomically (temporary file, ``fsync``, ``os.replace``).
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

from .problem import FORMAT

class _Store:
    """``DIR/manifest.json`` + ``DIR/chunks/chunk-NNNNNN.parquet``, each written atomically."""

    def __init__(self, out: str | os.PathLike, digest: str, description: dict, num_chunks: int):
        self.dir = Path(out)
        self.chunks = self.dir / "chunks"
        self.manifest = self.dir / "manifest.json"
        self.chunks.mkdir(parents=True, exist_ok=True)
        if self.manifest.exists():
            try:
                old = json.loads(self.manifest.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise ValueError(f"out = {str(self.dir)!r} holds an unreadable manifest.json ({err}); delete the directory or pass another out.") from err
            if old.get("problem_hash") != digest or old.get("format") != FORMAT:
                diff = [f"{k}: {old.get('description', {}).get(k)!r} -> {v!r}" for k, v in description.items()
                        if old.get("description", {}).get(k) != v]
                what = "; ".join(diff[:6]) if diff else "the gains, samples or model parameters differ"
                raise ValueError(
                    f"out = {str(self.dir)!r} holds a different sweep (manifest hash {str(old.get('problem_hash'))[:12]}, "
                    f"this one {digest[:12]}; {what}). Refusing to mix them: pass another out directory, or "
                    "delete this one to start over."
                )
        else:
            manifest = {"format": FORMAT, "problem_hash": digest, "num_chunks": num_chunks, "description": description}
            from .. import __version__

            manifest["netpbc_version"] = __version__
            self._atomic_write(self.manifest, json.dumps(manifest, indent=2, sort_keys=True).encode())
        for tmp in self.chunks.glob(".*.tmp"):  # left by a killed run
            try:
                tmp.unlink()
            except OSError:
                pass

    def path(self, i: int) -> Path:
        return self.chunks / f"chunk-{i:06d}.parquet"

    def load(self, i: int, lo: int, hi: int):
        import pandas as pd

        p = self.path(i)
        if not p.exists():
            return None
        try:
            df = pd.read_parquet(p, engine="pyarrow")
        except Exception:  # noqa: BLE001  (a damaged file is recomputed)
            return None
        if len(df) != hi - lo or int(df.index[0]) != lo:
            return None
        return df

    def write(self, i: int, df) -> None:
        p = self.path(i)
        tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex}.tmp")
        df.to_parquet(tmp, engine="pyarrow")
        self._sync_replace(tmp, p)

    def _atomic_write(self, target: Path, data: bytes) -> None:
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        tmp.write_bytes(data)
        self._sync_replace(tmp, target)

    @staticmethod
    def _sync_replace(tmp: Path, target: Path) -> None:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
        try:
            dfd = os.open(target.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dfd)
        except OSError:
            pass
        finally:
            os.close(dfd)
