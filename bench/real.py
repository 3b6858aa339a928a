"""The default detector and an advisory session over the real clips in ../shared/data/real/
(whole clips, nobody deciding); the same code as `clearfield bench real`. Contact sheets go
to bench-out/real/. Skipped, with a line saying so, where that folder is missing."""

from __future__ import annotations

from pathlib import Path

from app.lab.real_bench import SHARED_REAL, find_clips, run_real_benchmark, table


def run(out: Path = Path("bench-out"), clips: Path = SHARED_REAL) -> dict:
    if not clips.is_dir():
        print(f"== real footage: skipped, no clips at {clips}")
        return {"skipped": f"no clips at {clips}"}
    result = run_real_benchmark(find_clips([clips]), sheets=out / "real")
    print(f"== real footage ({clips}), default configuration, an advisory session with nobody "
          f"deciding, whole clips ({result['seconds']:.0f} s)")
    print(table(result["rows"]))
    print(f"contact sheets: {out / 'real'}/")
    return result
