"""`peak_rss_mib` reports the process's own peak, also in a child of a big parent (a bench started
from a notebook or a test runner), where ru_maxrss holds the parent's."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.runtime.evaluation.bench import peak_rss_mib

CHILD = ("import resource; from gaussianbev.runtime.evaluation.bench import peak_rss_mib; "
         "print(peak_rss_mib(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="VmHWM is Linux's /proc")
def test_a_child_of_a_big_parent_reports_its_own_peak():
    big = np.ones(600 * 2**20 // 8)  # 600 MiB, every page touched
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout
    del big
    peak, maxrss = (float(v) for v in out.split())
    assert maxrss > 600  # ru_maxrss, what the bench reported before: the parent's peak, carried through exec
    assert 10 < peak < maxrss - 500  # VmHWM: the child's own (Python, NumPy, ONNX Runtime imported)


def test_without_proc_it_falls_back_to_ru_maxrss(tmp_path):
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert peak_rss_mib(status=str(tmp_path / "absent")) >= kib / 1024 > 10
    status = tmp_path / "status"
    status.write_text("Name:\tpython\nVmPeak:\t  999999 kB\nVmHWM:\t  204800 kB\nVmRSS:\t  102400 kB\n")
    assert peak_rss_mib(status=str(status)) == 200.0
