"""The Khronos glTF validator (npm ``gltf-validator``) for the tests.

:func:`khronos_validator` returns a function ``validate(*paths) -> {path: issues}`` (the
validator's ``issues`` object: numErrors, numWarnings, messages, ...), installing the pinned npm
package into ``<repo>/.cache/npm`` (git-ignored) on first use when npm is there, or ``None`` with
the reason when node/npm are absent (the tests then skip and say so). An installed copy found
through ``NODE_PATH`` is used as is.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

VERSION = "2.0.0-dev.3.10"
PREFIX = Path(__file__).resolve().parents[1] / ".cache" / "npm"

_JS = r"""
const v = require('gltf-validator'); const fs = require('fs');
(async () => {
  const out = {};
  for (const p of process.argv.slice(1)) {
    const r = await v.validateBytes(new Uint8Array(fs.readFileSync(p)), {maxIssues: 0});
    out[p] = r.issues;
  }
  console.log(JSON.stringify(out));
})().catch(e => { console.error(String(e)); process.exit(1); });
"""

_cache: dict = {}


def _resolves(node: str, env: dict) -> bool:
    r = subprocess.run([node, "-e", "require.resolve('gltf-validator')"], capture_output=True, env=env, timeout=60)
    return r.returncode == 0


def khronos_validator():
    """(validate, None) or (None, why-not)."""
    if "v" in _cache:
        return _cache["v"]
    node = shutil.which("node")
    if node is None:
        _cache["v"] = (None, "node is not installed (the Khronos glTF validator is an npm package)")
        return _cache["v"]
    env = os.environ.copy()
    if not _resolves(node, env):
        env["NODE_PATH"] = str(PREFIX / "node_modules")
        if not _resolves(node, env):
            npm = shutil.which("npm")
            if npm is None:
                _cache["v"] = (None, "npm is not installed, so the glTF validator cannot be installed")
                return _cache["v"]
            PREFIX.mkdir(parents=True, exist_ok=True)
            import fcntl

            # one install at a time: the suite runs in parallel workers (pytest-xdist)
            with open(PREFIX / ".install.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if _resolves(node, env):  # another worker installed it meanwhile
                    r = subprocess.CompletedProcess([], 0, "", "")
                else:
                    r = subprocess.run([npm, "install", "--prefix", str(PREFIX), "--no-audit", "--no-fund",
                                        f"gltf-validator@{VERSION}"], capture_output=True, text=True, timeout=300)
            if r.returncode != 0 or not _resolves(node, env):
                # npm is there but the install failed: that is a failure of the set-up, not a skip
                raise RuntimeError(f"npm install gltf-validator@{VERSION} failed: {r.stderr[-2000:]}")

    def validate(*paths) -> dict:
        r = subprocess.run([node, "-e", _JS, *map(str, paths)], capture_output=True, text=True, env=env,
                           timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"gltf-validator failed: {r.stderr[-2000:]}")
        return json.loads(r.stdout)

    _cache["v"] = (validate, None)
    return _cache["v"]
