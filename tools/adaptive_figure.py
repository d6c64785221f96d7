"""Draw docs/adaptive_learning.png from the runs of docs/adaptive.md: `.venv/bin/python tools/adaptive_figure.py`."""
import json
from pathlib import Path
from mtd.experiment_identify import learning_figure
L = lambda p, n: json.loads(Path(p).read_text())["scenarios"][n]["learning"]
learning_figure({
    "feedback on, kappa 2 (100 runs)": L("runs/adaptive_main/summary.json", "adaptive_k2"),
    "feedback on, kappa 5 (100 runs)": L("runs/adaptive_main/summary.json", "adaptive_k5"),
    "feedback on, listening only (kappa 0, 30 runs)": L("runs/adaptive_passive/summary.json", "adaptive_k0"),
    "feedback off (u = 0), kappa 2 or 5 (40 runs)": L("runs/adaptive_nofb/summary.json", "adaptive_k2"),
}, "docs/adaptive_learning.png")
