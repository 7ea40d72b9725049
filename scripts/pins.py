"""pyproject.toml's pins, for the shell scripts that install this project's stack elsewhere.

  python3 scripts/pins.py NAME...           those packages' pins; a package pyproject.toml does
                                            not pin is an error naming it
  python3 scripts/pins.py --all-but NAME... every dependency but those
  python3 scripts/pins.py --extra NAME      an optional-dependencies group

Prints the pins on one line, space-separated. Reads pyproject.toml in the working directory.
"""

from __future__ import annotations

import re
import sys
import tomllib


def name_of(requirement: str) -> str:
  return re.split(r"[=<>!~ ;\[]", requirement)[0].lower()


def main(argv: list[str]) -> str:
  with open("pyproject.toml", "rb") as f:
    project = tomllib.load(f)["project"]
  deps = project["dependencies"]
  if argv[:1] == ["--extra"]:
    return " ".join(project["optional-dependencies"][argv[1]])
  if argv[:1] == ["--all-but"]:
    skip = {n.lower() for n in argv[1:]}
    return " ".join(d for d in deps if name_of(d) not in skip)
  pins = {name_of(d): d for d in deps}
  missing = [n for n in argv if n.lower() not in pins]
  if missing:
    sys.exit(f"pyproject.toml pins no {missing} (scripts/pins.py)")
  return " ".join(pins[n.lower()] for n in argv)


if __name__ == "__main__":
  print(main(sys.argv[1:]))
