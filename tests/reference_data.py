"""Where the tests find the reference π0+LIBERO release (``../shared`` beside the clone).

On a clone without it, the tests that need it skip with this reason; the rest still run.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("ACTPROBE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
PI0_LIBERO = SHARED / "data" / "actprobe-ref" / "pi0_libero"

requires_reference = pytest.mark.skipif(
    not (PI0_LIBERO / "metrics_logs").is_dir(),
    reason=f"reference data not found at {PI0_LIBERO} (set ACTPROBE_SHARED to the shared/ folder)",
)
