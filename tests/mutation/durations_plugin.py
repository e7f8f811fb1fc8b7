"""pytest plugin of the mutation runner (tests/mutation/run.py): writes, for each test node id of the session, its
duration in seconds (setup + call + teardown) and whether it passed, to the JSON file named by
$KINECAL_MUTATION_DURATIONS. With pytest-xdist the reports reach the controller's hook, so one file holds them all."""
import json
import os

_times = {}
_failed = set()


def pytest_runtest_logreport(report):
    _times[report.nodeid] = _times.get(report.nodeid, 0.0) + float(report.duration)
    if report.failed or report.skipped:
        _failed.add(report.nodeid)


def pytest_sessionfinish(session):
    path = os.environ.get("KINECAL_MUTATION_DURATIONS")
    if not path or hasattr(session.config, "workerinput"):  # only the controller (or a run without xdist) writes
        return
    with open(path, "w") as fh:
        json.dump({"seconds": _times, "not_passed": sorted(_failed)}, fh, indent=0)
