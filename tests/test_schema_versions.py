"""Which library schema versions a reader refuses (issue 14).

The rule (trajlib.library.schema, docs/library.md): the schema name must be
``hopper-trajlib/stance-library`` and the version semver MAJOR.MINOR.PATCH (non-negative
ASCII integers, no leading zeros) with MAJOR = SUPPORTED_MAJOR; a reader of major 1 reads
every 1.x, older or newer minor. Files below are otherwise valid: after editing an
attribute the attribute digest in the manifest is recomputed, so nothing but the version
can make the reader refuse.
"""

import json
import shutil
from pathlib import Path

import h5py
import pytest

from trajlib.library import (
    SCHEMA_NAME,
    SCHEMA_VERSION,
    SUPPORTED_MAJOR,
    LibraryFormatError,
    SchemaVersionError,
    check_schema,
    read_library,
    validate_library,
)
from trajlib.library.digest import ATTRS_KEY, _attrs_digest

DATA = Path(__file__).parent / "data"
COMMITTED = sorted(DATA.glob("stance-library-*.h5"))
NEWEST = DATA / f"stance-library-{SCHEMA_VERSION}.h5"
CUR_MAJOR, CUR_MINOR, CUR_PATCH = (int(x) for x in SCHEMA_VERSION.split("."))

REFUSED = {
    "major above": f"{SUPPORTED_MAJOR + 1}.0.0",
    "major far above": f"{SUPPORTED_MAJOR + 9}.{CUR_MINOR}.{CUR_PATCH}",
    "major below": f"{SUPPORTED_MAJOR - 1}.{CUR_MINOR + 1}.0",
    "negative major": f"-{SUPPORTED_MAJOR}.0.0",
    "negative minor": f"{SUPPORTED_MAJOR}.-1.0",
    "negative patch": f"{SUPPORTED_MAJOR}.0.-1",
    "two parts": f"{SUPPORTED_MAJOR}.{CUR_MINOR}",
    "one part": f"{SUPPORTED_MAJOR}",
    "four parts": f"{SCHEMA_VERSION}.0",
    "empty": "",
    "v prefix": f"v{SCHEMA_VERSION}",
    "plus sign": f"+{SCHEMA_VERSION}",
    "leading space": f" {SCHEMA_VERSION}",
    "trailing newline": f"{SCHEMA_VERSION}\n",
    "leading zero": f"0{SCHEMA_VERSION}",
    "leading zero minor": f"{SUPPORTED_MAJOR}.0{CUR_MINOR}.0",
    "underscore digits": f"{SUPPORTED_MAJOR}.1_0.0",
    "non-ASCII digit": f"\uff11.{CUR_MINOR}.0",  # fullwidth 1
    "pre-release": f"{SCHEMA_VERSION}-rc.1",
    "build metadata": f"{SCHEMA_VERSION}+build.5",
    "words": "one.two.three",
    "float": 1.2,
    "integer": SUPPORTED_MAJOR,
    "none": None,
}
ACCEPTED = {
    "current": SCHEMA_VERSION,
    "patch above": f"{CUR_MAJOR}.{CUR_MINOR}.{CUR_PATCH + 1}",
    "minor above": f"{CUR_MAJOR}.{CUR_MINOR + 1}.0",
    "minor far above": f"{CUR_MAJOR}.{CUR_MINOR + 97}.3",
    "oldest minor": f"{CUR_MAJOR}.0.0",
}


def test_refused_and_accepted_tables_bracket_the_current_version():
    assert SUPPORTED_MAJOR == CUR_MAJOR
    assert {p.name for p in COMMITTED} >= {"stance-library-1.0.0.h5", NEWEST.name}


@pytest.mark.parametrize("version", REFUSED.values(), ids=REFUSED.keys())
def test_check_schema_refuses(version):
    """Reference: the rule above; each of these breaks it in one way."""
    with pytest.raises(SchemaVersionError, match="schema_version"):
        check_schema(SCHEMA_NAME, version)


@pytest.mark.parametrize("version", ACCEPTED.values(), ids=ACCEPTED.keys())
def test_check_schema_accepts_every_1x_and_returns_its_minor(version):
    assert check_schema(SCHEMA_NAME, version) == int(version.split(".")[1])


@pytest.mark.parametrize("name", [None, "", "hopper-trajlib/flight-library", SCHEMA_NAME + " "])
def test_check_schema_refuses_another_schema_name(name):
    with pytest.raises(SchemaVersionError, match="schema"):
        check_schema(name, SCHEMA_VERSION)


def _set_attrs(path, **attrs):
    """Set root attributes of a library file (None: delete) and recompute the manifest's
    attribute digest, so that the file stays otherwise valid."""
    with h5py.File(path, "a") as f:
        for k, v in attrs.items():
            if v is None:
                del f.attrs[k]
            else:
                f.attrs[k] = v
        manifest = json.loads(f.attrs["manifest"])
        manifest[ATTRS_KEY] = _attrs_digest(f)
        f.attrs["manifest"] = json.dumps(manifest)
    return path


def _edited(tmp_path, **attrs):
    """A copy of the newest committed file with root attributes set."""
    path = tmp_path / "edited.h5"
    shutil.copy(NEWEST, path)
    return _set_attrs(path, **attrs)


FILE_REFUSED = {k: v for k, v in REFUSED.items() if v is not None}


@pytest.mark.parametrize("version", FILE_REFUSED.values(), ids=FILE_REFUSED.keys())
def test_reader_refuses_a_file_of_that_version(tmp_path, version):
    path = _edited(tmp_path, schema_version=version)
    with pytest.raises(SchemaVersionError):
        read_library(path)
    rep = validate_library(path)
    assert not rep.ok and rep.readable


def test_edited_file_is_otherwise_valid(tmp_path):
    """The control: the same edit that keeps the version reads, with the digest checked."""
    lib = read_library(_edited(tmp_path, schema_version=SCHEMA_VERSION, created="2000-01-01"))
    assert lib.attrs["schema_version"] == SCHEMA_VERSION


@pytest.mark.parametrize("version", ACCEPTED.values(), ids=ACCEPTED.keys())
def test_reader_accepts_a_file_of_any_1x(tmp_path, version):
    lib = read_library(_edited(tmp_path, schema_version=version))
    assert lib.attrs["schema_version"] == version


@pytest.mark.parametrize("attr", ["schema_version", "schema"])
def test_reader_refuses_a_file_without_the_attribute(tmp_path, attr):
    with pytest.raises(LibraryFormatError, match=attr):
        read_library(_edited(tmp_path, **{attr: None}))


def test_negative_minor_cannot_make_required_records_optional(tmp_path):
    """A 1.2 file without /records/status is refused; "1.-1.0" must not let it read as
    all-converged (older minors fill missing newer records with 0 = converged)."""
    path = _edited(tmp_path)
    with h5py.File(path, "a") as f:
        del f["records/status"]
        manifest = json.loads(f.attrs["manifest"])
        manifest.pop("records/status", None)
        f.attrs["manifest"] = json.dumps(manifest)
    with pytest.raises(LibraryFormatError, match="records/status"):
        read_library(_set_attrs(path))  # its attributes went too: digest recomputed
    with pytest.raises(LibraryFormatError):
        read_library(_set_attrs(path, schema_version=f"{SUPPORTED_MAJOR}.-1.0"))


@pytest.mark.parametrize("path", COMMITTED, ids=[p.stem for p in COMMITTED])
def test_committed_older_files_still_read(path):
    """Reference: the version in the file name; every committed file must keep reading."""
    version = path.stem.removeprefix("stance-library-")
    lib = read_library(path)
    assert lib.attrs["schema"] == SCHEMA_NAME and lib.attrs["schema_version"] == version
    assert check_schema(SCHEMA_NAME, version) == int(version.split(".")[1])
    assert lib.converged.all()
