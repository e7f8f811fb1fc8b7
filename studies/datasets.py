"""The measured data sets installed with kinecal, and their names on the command line.

``kinecal-data:NAME`` names a bundled data set wherever a robot or a data file is expected (``--robot``,
``--data``, a config file, ``calibrate(robot=..., data=...)``): as a robot it is the set's URDF, as data its
measurement table; ``kinecal-data:NAME/FILE`` is one file of the set. The prefix cannot be taken for an
example-robot-data name (``ur10`` alone is the simulated UR10 of example-robot-data) nor for a relative path
(a folder named ``kinecal-data:`` would need ``./kinecal-data:...``). ``kinecal data`` lists them with their paths.

The files come from the FIGAROH examples (Apache-2.0); data/real/README.md beside this module describes them and
NOTICE at the top of the distribution names their sources and licences.
"""
from __future__ import annotations

import os

PREFIX = "kinecal-data:"
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "real")

# name -> the files and the chain they are measured on (README.md beside the data says how they were measured)
DATASETS = {
    "ur10": {"robot": "ur10_robot.urdf", "data": "ur10_handeye_23.csv", "base_frame": "universe",
             "tool_frame": "wrist_3_link", "measure": "pose",
             "about": "UR10 (LAAS), camera on the flange, chessboard: 23 poses, 6D pose"},
    "tiago": {"robot": "tiago_48_schunk.urdf", "data": "tiago_qualisys_34.csv", "base_frame": "universe",
              "tool_frame": "wrist_ft_tool_link", "measure": "position",
              "about": "TIAGo torso + arm, Qualisys motion capture: 34 poses, marker position"},
}


class DataSetError(ValueError):
    """A kinecal-data: name that names no installed data set or file (the message lists what is installed)."""


def installed() -> dict:
    """{name: record} of the data sets whose files are installed, each record with absolute 'robot' and 'data'
    paths (and 'files': every file of the set's folder)."""
    out = {}
    for name, rec in DATASETS.items():
        folder = os.path.join(ROOT, name)
        if os.path.isfile(os.path.join(folder, rec["robot"])) and os.path.isfile(os.path.join(folder, rec["data"])):
            out[name] = {**rec, "folder": folder, "robot": os.path.join(folder, rec["robot"]),
                         "data": os.path.join(folder, rec["data"]), "files": sorted(os.listdir(folder))}
    return out


def resolve(value, role: str):
    """The file that `value` names: `value` itself unless it starts with kinecal-data:, else the URDF
    (role 'robot') or the measurement table (role 'data') of the named set, or the named file of it.
    DataSetError naming the option and what is installed otherwise."""
    if not isinstance(value, str) or not value.startswith(PREFIX):
        return value
    sets = installed()
    listing = ", ".join(PREFIX + n for n in sets) or "none (the package's data folder is missing)"
    name, _, file = value[len(PREFIX):].partition("/")
    if name not in sets:
        raise DataSetError(f"--{role} {value}: no installed data set '{name}'; installed: {listing} "
                           f"(kinecal data lists them)")
    if not file:
        return sets[name][role]
    path = os.path.join(sets[name]["folder"], file)
    if os.path.basename(file) != file or not os.path.isfile(path):
        raise DataSetError(f"--{role} {value}: data set '{name}' has no file '{file}'; its files: "
                           f"{', '.join(sets[name]['files'])}")
    return path


def command(name: str, rec: dict, cv: int = 5) -> str:
    """The kinecal calibrate command line of an installed data set, by its installed names."""
    return (f"kinecal calibrate --robot {PREFIX}{name} --data {PREFIX}{name} --base-frame {rec['base_frame']} "
            f"--tool-frame {rec['tool_frame']} --measure {rec['measure']} --cv {cv}")


def listing() -> list[str]:
    """The lines of `kinecal data`: each installed set, its files and paths, and the command that calibrates it."""
    sets = installed()
    if not sets:
        return [f"no data sets installed (expected in {ROOT})"]
    lines = [f"data sets installed with kinecal (in {ROOT}; sources and licences: README.md there, NOTICE):"]
    for name, rec in sets.items():
        lines += [f"  {PREFIX}{name}: {rec['about']}",
                  f"    --robot {PREFIX}{name}  ->  {rec['robot']}",
                  f"    --data  {PREFIX}{name}  ->  {rec['data']}",
                  f"    {command(name, rec)}"]
    return lines
