"""Short terminal lines for the calibrate job: a long list (18 unidentifiable parameters of an over-complete model,
the rows a robust loss down-weighted) becomes one line that says how many, why, and where the full list is;
``--verbose`` (``verbose=True`` in Python) prints the full text instead.

The full lists are never lost: result.json holds them as fields (``identifiability``, ``robust``), and
``kinecal identify`` gives the identifiability table of a chain.
"""
from __future__ import annotations

LINE = 120  # characters: a message this short is printed whole, a longer list is summarised
WHERE = "list: --verbose, result.json, kinecal identify"


def _why(parameters) -> str:
    """Why the parameters of a notice are not identifiable, counted by reason."""
    unseen = sum(1 for p in parameters if p.reason == "unobserved")
    confounded = len(parameters) - unseen
    if not unseen:
        return "confounded with others"
    if not confounded:
        return "not seen by the data"
    return f"{confounded} confounded, {unseen} unobserved"


def notice_line(notice, verbose: bool = False) -> str:
    """One terminal line for a solver Notice: its full message when short or when `verbose`; for a notice about a
    list of parameters (unidentifiable ones fixed, or set by the prior alone), otherwise, their count, why, and
    where the list is."""
    full = "warning: " + notice.message
    if verbose or len(full) <= LINE or not notice.parameters:
        return full
    n = len(notice.parameters)
    why = _why(notice.parameters)
    if notice.kind == "prior_only":
        return f"warning: {n} parameters set by their prior alone ({why}); {WHERE}"
    if notice.kind == "fixed_unidentifiable":
        return f"warning: {n} unidentifiable parameters fixed ({why}); {WHERE}"
    return f"warning: {notice.kind}: {n} parameters; {WHERE}"


def outliers_line(outliers, loss, verbose: bool = False, shown: int = 3) -> str:
    """One line for the rows a robust loss down-weighted (weight below 0.5): all of them under `verbose`, else the
    first `shown` and how many more (every row's weight is in result.json "robust")."""
    items = [f"{o['row']} ({o['weight']:.2g})" for o in outliers]
    text = f"{len(outliers)} row(s) down-weighted by the {loss} loss: "
    if verbose or len(items) <= shown:
        return text + ", ".join(items)
    return text + ", ".join(items[:shown]) + f", ... {len(items) - shown} more; list: --verbose, result.json"
