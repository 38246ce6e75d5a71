"""Runs a test's script in a child interpreter per numba thread count (NUMBA_NUM_THREADS is read when
numba is imported), and the digest the child scripts print so that the parent can compare their states.
"""

import functools
import json
import os
import subprocess
import sys

# prepended to a child script: digest(*arrays), the sha256 of the arrays' bytes in C order
DIGEST = r"""
import hashlib
import numpy as np

def digest(*arrays):
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
"""


@functools.cache
def run_child(script: str, threads: int) -> dict:
    """The JSON the script (after DIGEST) prints to stdout, run with NUMBA_NUM_THREADS=threads."""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    done = subprocess.run([sys.executable, "-c", DIGEST + script], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)
