"""The soak's short version (bench/soak.py): 20 randomized fault schedules on a time-scaled bench,
each checked against the simulator's truth; every scan completes after at most three resumes,
every run ends cleanly or with one line naming the fault, and no view is lost, doubled or
captured at a wrong angle."""

import importlib.util

from conftest import REPO

_spec = importlib.util.spec_from_file_location("soak", REPO / "bench" / "soak.py")
soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soak)


def test_twenty_fault_schedules_lose_double_or_corrupt_no_view(tmp_path):
    table, rows = soak.soak(20, workers=2, views=6, time_scale=30.0, seed=1, out=tmp_path)
    total = table[-1]
    assert total["kind"] == "all" and total["schedules"] == 20
    crashes = [(r["kinds"], [x.get("detail") for x in r["runs"] if x["result"] == "crash"])
               for r in rows if r["crashes"]]
    assert total["crashes"] == 0, crashes
    assert total["lost"] == total["doubled"] == total["corrupt"] == 0, table
    assert total["completed"] == 20, [(r["kinds"], r["runs"]) for r in rows if not r["finished"]]
    assert not [r["leftover_tmp"] for r in rows if r.get("leftover_tmp")]
    # the schedules did stop scans: runs killed or ended by a named fault, then resumed
    assert sum(len(r["runs"]) > 1 for r in rows) >= 3
