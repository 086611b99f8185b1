"""The error a command raises for bad input the user can fix: `r2diff` prints its one line and exits 2."""


class InputError(ValueError):
    """A missing or unreadable file, a value the engine refuses, an output path that cannot be written."""


def check_output_path(path: str, what: str = "output", create_parents: bool = False) -> None:
    """An output file can be written at `path`: it is not a folder, and its folder exists (or, with
    `create_parents`, can be made: the nearest existing ancestor is a folder)."""
    import os

    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory; the {what} is a file")
    parent = os.path.dirname(os.path.abspath(path))
    ancestor = parent
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise InputError(f"{path}: {ancestor} is a file, not a folder")
    if ancestor != parent and not create_parents:
        raise InputError(f"{path}: the folder {parent} does not exist")


def engine_message(path: str, err: Exception) -> str:
    """The first line of an engine error about the file at `path`, named once: the engine's messages already begin
    with the path when they are about the file."""
    text = str(err).splitlines()[0] if str(err) else err.__class__.__name__
    return text if text.startswith(str(path)) else f"{path}: {text}"


def check_run_dir(path: str, option: str = "--out") -> None:
    """A run directory can be made or reused at `path`: it is not a file, and no file stands where a folder above it
    would be."""
    import os

    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"{option} {path}: is a file; it is the run directory to write")
    ancestor = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise InputError(f"{option} {path}: {ancestor} is a file, not a folder")
