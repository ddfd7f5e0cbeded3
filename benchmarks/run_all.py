"""Run every benchmark in turn (``make bench``); each prints its table and saves JSON under bench_out/."""

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

for name in ("bench_markers", "bench_flow", "bench_twist", "bench_stereo", "bench_batch", "bench_live", "bench_report", "bench_speed", "bench_suite"):
    print(f"\n===== {name} =====", flush=True)
    try:
        runpy.run_path(str(HERE / f"{name}.py"), run_name="__main__")
    except SystemExit as exc:  # each script ends with sys.exit(main())
        if exc.code:
            raise
