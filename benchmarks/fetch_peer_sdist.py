"""Fetch spatial-correlation-sampler's sdist into .carry/ for the device's side-by-side benchmark (device_run.sh
builds it there, where nothing can be downloaded).

`pip download` of this sdist fails: preparing its metadata imports torch in an isolated build environment. So this
asks pip (its configured index, verbose) where the file is, and fetches that link itself.
"""

import re
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

PEER = "spatial-correlation-sampler"
VERSION = "0.5.0"
CARRY = Path(__file__).resolve().parents[1] / ".carry"


def main():
    name = f"spatial_correlation_sampler-{VERSION}.tar.gz"
    target = CARRY / name
    if target.exists():
        print(f"{target.name} already in .carry/")
        return
    with tempfile.TemporaryDirectory() as scratch:
        log = subprocess.run([sys.executable, "-m", "pip", "download", "-vvv", "--no-deps", "--no-binary", ":all:",
                              f"{PEER}=={VERSION}", "-d", scratch], capture_output=True, text=True).stdout
    links = re.findall(r"(https?://\S+/" + re.escape(name) + r")", log)
    if not links:
        sys.exit(f"fetch_peer_sdist: pip named no link to {name}")
    CARRY.mkdir(exist_ok=True)
    partial = target.with_suffix(".partial")
    urllib.request.urlretrieve(links[0], partial)
    partial.replace(target)  # atomic: a cut-off download never looks like the sdist
    print(f"fetched {target.name} into .carry/")


if __name__ == "__main__":
    main()
