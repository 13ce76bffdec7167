"""Golden byte vectors of every message type, checked in; see ``regenerate``."""

from pathlib import Path

GOLDEN_DIR = Path(__file__).parent


def vector_path(type_name: str) -> Path:
    """The ``.msgpack`` file holding the golden bytes of one message type."""
    return GOLDEN_DIR / f"{type_name}.msgpack"


def expected_path(type_name: str) -> Path:
    """The ``.json`` file holding the plain dict a generic MessagePack reader must get."""
    return GOLDEN_DIR / f"{type_name}.json"
