"""The synth issue's demo-preset checks, printed as a table: build time, detectability of the rendered
markers, and the LBS baseline's difficulty against the paper's LBS row.

    python benchmarks/synth_demo.py [SUBJECT]      (no SUBJECT: builds out/bench/demo with soma synth)

Targets: detection >= 85% of the easy markers (black side >= 20 px at <= 45 deg) with <= 2% wrong ids;
LBS of the bind markers driven by motion.bvh: mean 8-20 mm, P90 18-35 mm (the paper: 13.1 and 26.0 mm);
build <= 10 min on a 2-core machine. The build line also gives the CPU time of all the build's processes and
the load average around it: on a shared machine the wall time says as much about the neighbours as about synth.
"""

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from soma_cli.capture.detection import DetectorSettings, MarkerDetector
    from soma_cli.evaluation.synthetic import detection_rates, lbs_marker_errors

    build_s = None
    if len(sys.argv) > 1:
        subject = Path(sys.argv[1])
    else:
        subject = Path("out/bench/demo")
        subject.parent.mkdir(parents=True, exist_ok=True)
        load_before = os.getloadavg()[0]
        cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "soma_cli", "synth", str(subject), "--preset", "demo", "--force"],
                       check=True, stdout=subprocess.DEVNULL)
        build_s = time.perf_counter() - started
        cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
        build_cpu_s = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
        load_after = os.getloadavg()[0]
    for windows in ((13,), (3, 13, 23)):
        rates = detection_rates(subject, every=10, detector=MarkerDetector(DetectorSettings(threshold_windows=windows)))
        print(f"detection, threshold windows {windows}: {rates.easy_found}/{rates.easy} = {rates.recall:.1%} of the "
              f"easy markers (target >= 85%), wrong ids {rates.wrong_rate:.2%} (target <= 2%)")
    e = lbs_marker_errors(subject) * 1000
    print(f"LBS vs truth: mean {e.mean():.1f} mm (target 8-20), median {np.median(e):.1f} mm, "
          f"P90 {np.percentile(e, 90):.1f} mm (target 18-35); the paper's LBS: 13.1 / 26.0 mm")
    if build_s is not None:
        print(f"build time: {build_s / 60:.1f} min (target <= 10 min); CPU {build_cpu_s / 60:.1f} min over all "
              f"processes; load average {load_before:.1f} before, {load_after:.1f} after on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
