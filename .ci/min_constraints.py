"""Print a pip constraints file pinning every declared dependency to its floor.

The floors come from pyproject.toml itself (``name>=X`` becomes ``name==X``): the project's
runtime dependencies and every optional extra except ``test`` (the test tools float).
Used by ``.ci/min-versions``.
"""

import re
import sys
import tomllib

with open(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
reqs = list(project["dependencies"])
for extra, deps in project.get("optional-dependencies", {}).items():
    if extra != "test":
        reqs += [d for d in deps if not d.startswith(project["name"])]
pins = {}
for r in reqs:
    m = re.fullmatch(r"\s*([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*>=\s*([^,;\s]+)\s*", r)
    if not m:
        sys.exit(f"min_constraints: {r!r} has no plain '>=' floor")
    pins[m.group(1).lower()] = m.group(3)
for name, v in sorted(pins.items()):
    print(f"{name}=={v}")
