"""Write the base (torch-free) requirements of a built mintrl wheel, one per line.

Used by the Dockerfile so the dependency layers are cached apart from the source: the list
changes only when pyproject.toml's dependencies do.  ``python3 requirements.py WHEEL OUT``
"""

import sys
import zipfile


def main(wheel: str, out: str) -> None:
    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        lines = z.read(meta).decode().splitlines()
    reqs = [line.split(":", 1)[1].strip() for line in lines
            if line.startswith("Requires-Dist:") and "extra ==" not in line]
    with open(out, "w") as f:
        f.write("\n".join(sorted(reqs)) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
