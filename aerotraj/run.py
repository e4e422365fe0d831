"""A mission's run folder: the mission runs in out/.work with the configuration it used
(config.json), its products are written there, then moved up into `out` only when the mission
succeeded, report.json last, so a failed run leaves no file that looks complete."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from aerotraj.config import MissionConfig


def run_demo(scene, config: MissionConfig, out: Path, progress=None, known_buildings=None) -> dict:
    """Run a mission on `scene` and write everything into `out`; returns the report.
    `known_buildings`: what the mission plans on when recon is off."""
    from aerotraj.mission import Mission
    from aerotraj.report import write_products
    from aerotraj.report_eval import EVAL_NICE, TRUTH_SPACING, BuildingEvaluator

    out = Path(out)
    work = out / ".work"
    if work.exists():
        shutil.rmtree(work)
    for stale in ("report.json", "report.html"):
        (out / stale).unlink(missing_ok=True)
    t0 = time.time()
    work.mkdir(parents=True)
    config.save(work / "config.json")
    # Each building is evaluated from its session's files while the drone flies on.
    with BuildingEvaluator(scene, config, work, TRUTH_SPACING, workers=1, nice=EVAL_NICE) as during:
        result = Mission(scene, config, work, progress, known_buildings=known_buildings, on_building=during.submit).run()
        report = write_products(result, scene, work, time.time() - t0, during)
    for p in sorted(work.iterdir()):
        if p.name in ("cloud", "report.json"):
            continue
        target = out / p.name
        if target.exists():
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        p.replace(target)
    (work / "report.json").replace(out / "report.json")
    shutil.rmtree(work, ignore_errors=True)
    return report
