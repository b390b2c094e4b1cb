"""Coverage-guided fuzzing of the glTF reader (atheris, libFuzzer's engine for Python).

Every input is written as a .glb or .gltf (its first byte chooses) and read by
`crowd.exchange.gltf_io.load`; it must load or raise a CrowdError. Anything else — another
exception, a hang past libFuzzer's -timeout, memory past -rss_limit_mb — is a finding:
libFuzzer stops and writes the input as crash-<hash> in the working folder. Keep each finding
as a case in tests/test_fuzz.py or tests/test_gltf_io.py once fixed.

The seed corpus is two small models of our own (a .gltf with a data URI and the .glb the
writer makes of it) in tools/fuzz_corpus/ (written there when it is empty); the inputs
libFuzzer finds that reach new code go to a temporary folder, which it names at the end.

    .venv/bin/python -m pip install atheris
    .venv/bin/python tools/fuzz_gltf.py -max_total_time=180 -rss_limit_mb=4096 -timeout=20
"""

from __future__ import annotations

import os
import sys
import tempfile
import warnings
from pathlib import Path

import atheris

with atheris.instrument_imports():
    from crowd.errors import CrowdError
    from crowd.exchange import gltf_io

CORPUS = Path(__file__).resolve().parent / "fuzz_corpus"
WORK = Path(tempfile.mkdtemp(prefix="crowd-fuzz-"))


def seeds() -> None:
    """A two-bone strip with a walk-like clip, as .gltf (data URI) and .glb."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_gltf_io import Gltf

    CORPUS.mkdir(exist_ok=True)
    gltf = Gltf().write(WORK)
    (CORPUS / "strip.gltf").write_bytes(b"\x01" + gltf.read_bytes())
    gltf_io.save(gltf_io.load(gltf), WORK / "strip.glb")
    (CORPUS / "strip.glb").write_bytes(b"\x00" + (WORK / "strip.glb").read_bytes())


def one_input(data: bytes) -> None:
    if not data:
        return
    path = WORK / ("case.glb" if data[0] % 2 == 0 else "case.gltf")
    path.write_bytes(data[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            gltf_io.load(path)
        except CrowdError:
            pass


def main() -> None:
    if not CORPUS.is_dir() or not any(CORPUS.iterdir()):
        seeds()
    os.environ.setdefault("PYTHONHASHSEED", "0")
    found = WORK / "corpus"
    found.mkdir()
    print(f"new inputs go to {found}", file=sys.stderr)
    atheris.Setup([sys.argv[0], *sys.argv[1:], str(found), str(CORPUS)], one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
