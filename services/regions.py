"""The facial regions (SPEC section 3): names, mask labels, aliases. The one table every part uses.

A region mask is a uint8 image whose label ``i + 1`` is ``REGIONS[i]``; 0 is outside the face.
The paper measures forehead, temples, nose, cheeks and chin (Table 1); the upper eyelids take
the forehead's exemplar when none of their own is given (``EXEMPLAR_FALLBACK``).
"""

from __future__ import annotations

from services.errors import InvalidInput

REGIONS: tuple[str, ...] = ("forehead", "temples", "nose", "cheeks", "chin", "upper_eyelids")
#: name -> mask label
REGION_LABELS: dict[str, int] = {name: i + 1 for i, name in enumerate(REGIONS)}
#: mask label -> name
LABEL_REGIONS: dict[int, str] = {label: name for name, label in REGION_LABELS.items()}
ALIASES: dict[str, str] = {
    "temple": "temples",
    "cheek": "cheeks",
    "eyelid": "upper_eyelids",
    "eyelids": "upper_eyelids",
    "upper_eyelid": "upper_eyelids",
}
#: a region without an exemplar of its own borrows this one's
EXEMPLAR_FALLBACK: dict[str, str] = {"upper_eyelids": "forehead"}


def canonical(name: str) -> str | None:
    """The canonical region name for ``name`` (case, ``-`` and spaces, plurals, aliases), or None."""
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    key = ALIASES.get(key, key)
    return key if key in REGION_LABELS else None


def region_name(name: str) -> str:
    """The canonical region name (``temples``, ``upper_eyelids``...) or ``InvalidInput``."""
    key = canonical(name)
    if key is None:
        raise InvalidInput(f"unknown region {name!r}: expected one of {', '.join(REGIONS)}")
    return key
