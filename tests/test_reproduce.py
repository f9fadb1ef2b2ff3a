"""`cdpr reproduce-paper --quick`: the whole study runs and its report carries every table."""

from __future__ import annotations

import json
import re

from click.testing import CliRunner

from cdpr_cli.cli import cli


def test_reproduce_paper_quick(tmp_path):
    out = tmp_path / "repro"
    res = CliRunner().invoke(cli, ["reproduce-paper", "-o", str(out), "--quick"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    text = (out / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "forward dynamics", "CPU time per filter step", "§5.2",
                    "§5.5 circle", "§5.6 spiral"):
        assert heading in text
    # Table 1's first row: cdpr's EKF-UK x next to the paper's 1.08e-4, and it equals the run's metrics
    row = next(line for line in text.splitlines() if line.startswith("| position RMS | x |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5] == "1.08e-4"
    m = json.loads((out / "runs" / "line_ekf-uk" / "metrics.json").read_text())
    assert cells[4] == f"{m['position_error']['rms']['x']:.2e}".replace("e-0", "e-")
    assert re.search(r"\| σ \(cdpr\) \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ \|", text)
    assert (out / "band.json").is_file() and (out / "figures" / "rms.png").is_file()
    assert len(list((out / "runs").iterdir())) == 16  # 13 paper cases + the 3 line runs on the compiled loop
    cpu = [json.loads((out / "runs" / f"{k}_ekf-uk" / "metrics.json").read_text())["timing"] for k in ("line", "cpu")]
    assert cpu[0]["engine"] == "numpy" and cpu[1]["engine"] in ("compiled", "numpy")
    fig8 = next(ln for ln in text.splitlines() if ln.startswith("| EKF-UK |") and ln.count("|") == 9)
    assert fig8.split("|")[8].strip().startswith(f"{cpu[1]['step_median_s']:.2e}".replace("e-0", "e-")[:4])
