"""``inspect quality`` on two reviewers' verdicts, against numbers computed by hand.

Four captions: c1 and c2 (covla) say "pedestrian: yes", c3 and c4 (wod_e2e) say "no". The audit
flagged c3 for ``speed`` and c4 for ``speed`` and ``missing_class``.

========  =================  =================
caption   alice (ped, speed)  bob (ped, speed)
========  =================  =================
c1        right, right        right, right
c2        wrong, right        right, right
c3        right, wrong        right, wrong
c4        wrong, right        wrong, wrong
========  =================  =================

* pedestrian accuracy 5/8; Wilson 95 %: p = .625, z^2/n = .48018, centre .86509 / 1.48018 =
  .58445, half-width z sqrt(.029297 + .015006) / 1.48018 = .27871: [.3057, .8632];
* pedestrian precision TP / (TP + FP) = 3 / 4 (c1 x2, c2 bob; c2 alice), recall
  TP / (TP + FN) = 3 / 5 (FN: c4 x2);
* speed accuracy 5/8 overall, 4/4 on covla (Wilson [(1 + .48018) - .48018] / 1.96037 ... lower
  .5101, upper 1), 1/4 on wod_e2e;
* whole caption right (no part wrong): alice c1, bob c1 and c2: 3/8;
* rule ``speed``: 4 verdicts on flagged captions, speed wrong in 3: 3/4; ``missing_class``: 2/2;
* Cohen's kappa over the 8 shared items: agreement 6/8, chance (5*5 + 3*3) / 64 = .53125,
  kappa = (.75 - .53125) / .46875 = 7/15; per part: pedestrian .5, speed .5.
"""

from __future__ import annotations

import json

import pytest
from review_fixtures import answer, review
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.review.quality import cohen_kappa, wilson
from poutine_label.review.records import write_review
from poutine_label.store import CaptionStore

TABLE = {
    "c1": (("right", "right"), ("right", "right")),
    "c2": (("wrong", "right"), ("right", "right")),
    "c3": (("right", "wrong"), ("right", "wrong")),
    "c4": (("wrong", "right"), ("wrong", "wrong")),
}
FLAGS = {"c1": [], "c2": [], "c3": ["speed"], "c4": ["speed", "missing_class"]}


@pytest.fixture
def two_reviewers(tmp_path):
    store = CaptionStore.create(tmp_path / "store")
    for name, by in TABLE.items():
        covla = name in ("c1", "c2")
        for reviewer, (ped, speed) in zip(("alice", "bob"), by, strict=True):
            write_review(
                store,
                review(
                    f"b2:{name}",
                    reviewer,
                    dataset="covla" if covla else "wod_e2e",
                    answer=answer(yes=("pedestrian",) if covla else ()),
                    verdicts={"pedestrian": ped, "speed": speed},
                    flags=FLAGS[name],
                ),
            )
    # an older verdict of alice on c1 that her later one replaces: it must not count
    write_review(store, review("b2:c1", "alice", -10, verdicts={"pedestrian": "wrong", "speed": "wrong"}))
    return store


def test_quality_json_gives_known_accuracies_intervals_and_kappa(two_reviewers):
    out = CliRunner().invoke(
        app, ["inspect", "quality", "--store", str(two_reviewers.root), "--format", "json"]
    )
    assert out.exit_code == 0, out.output
    data = json.loads(out.stdout)
    assert data["verdicts"] == 8 and data["captions"] == 4 and data["reviewers"] == ["alice", "bob"]
    overall = data["groups"]["overall"]
    ped = overall["parts"]["pedestrian"]
    assert (ped["k"], ped["n"]) == (5, 8)
    assert ped["value"] == 0.625 and ped["low"] == pytest.approx(0.3057, abs=1e-4)
    assert ped["high"] == pytest.approx(0.8632, abs=1e-4)
    cls = overall["classes"]["pedestrian"]
    assert (cls["tp"], cls["fp"], cls["fn"], cls["tn"]) == (3, 1, 2, 2)
    assert cls["precision"]["value"] == 0.75 and cls["recall"]["value"] == 0.6
    assert overall["parts"]["speed"]["value"] == 0.625
    assert overall["parts"]["command"]["n"] == 0 and overall["parts"]["command"]["value"] is None
    assert overall["caption_right"]["value"] == 3 / 8
    covla = data["groups"]["covla"]["parts"]["speed"]
    assert covla["value"] == 1.0 and covla["low"] == pytest.approx(0.5101, abs=1e-4) and covla["high"] == 1.0
    assert data["groups"]["wod_e2e"]["parts"]["speed"]["value"] == 0.25
    assert data["rules"]["speed"]["value"] == 0.75 and data["rules"]["speed"]["n"] == 4
    assert data["rules"]["missing_class"]["value"] == 1.0
    assert data["rules"]["length"]["n"] == 0
    assert data["kappa"] == pytest.approx(7 / 15)
    pair = data["agreement"][0]
    assert pair["reviewers"] == ["alice", "bob"] and pair["items"] == 8 and pair["observed_agreement"] == 0.75
    assert pair["parts"] == {"pedestrian": pytest.approx(0.5), "speed": pytest.approx(0.5)}


def test_quality_table_shows_intervals(two_reviewers):
    out = CliRunner(env={"NO_COLOR": "1", "COLUMNS": "200"}).invoke(
        app, ["inspect", "quality", "--store", str(two_reviewers.root)]
    )
    assert out.exit_code == 0, out.output
    assert "62.5% [30.6%, 86.3%] (5/8)" in out.stdout and "0.467" in out.stdout


def test_wilson_and_kappa_edges():
    assert wilson(0, 0) is None
    low, high = wilson(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)
    assert cohen_kappa([]) is None
    assert cohen_kappa([("right", "right")] * 3) is None  # chance agreement is certain
    assert cohen_kappa([("right", "wrong"), ("wrong", "right")]) == pytest.approx(-1.0)


def test_the_report_has_a_quality_section(two_reviewers, tmp_path):
    from poutine_label.audit.report import build_report

    result = build_report(two_reviewers, tmp_path / "report")
    html = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    section = html[html.index('<section id="quality">') : html.index('<section id="gallery">')]
    assert "8 verdict(s) on 4 caption(s) by alice, bob" in section and "0.467" in section
    row = section[section.index('data-part="pedestrian"') :].split("</tr>")[0]
    assert "62.5% [30.6, 86.3] (5/8)" in row and "75.0% [30.1, 95.4] (3/4)" in row  # overall, covla
    assert result["frames"] == 0
