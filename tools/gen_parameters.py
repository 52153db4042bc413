"""Write docs/parameters.md from the settings dataclasses (run after changing a setting)."""

from __future__ import annotations

from pathlib import Path

from scim_ros.data.atomic import atomic_write_text
from scim_ros.ros.settings import PARAMETERS_DOC, parameters_markdown

if __name__ == "__main__":
    out = Path(__file__).resolve().parents[1] / PARAMETERS_DOC
    atomic_write_text(out, parameters_markdown())
    print(f"wrote {out}")
