"""Tests for affordance_ros.learn.csvfiles: one test per validation rule, safe writers."""

from __future__ import annotations

import codecs
import os
import re
import threading
import time

import pytest
from data_rows import GRID, IMAGES, cross, cross_dir, label, pref, write

from affordance_ros.learn.csvfiles import (
    CROSS_COLUMNS,
    LABEL_COLUMNS,
    PREFERENCE_COLUMNS,
    SPLIT_COLUMNS,
    CsvAppender,
    SharedAppender,
    next_query_index,
    read_labels,
    read_preferences,
    read_splits,
    write_csv_atomic,
)
from affordance_ros.learn.records import DataError, Preference


@pytest.mark.parametrize(("change", "message"), [
    ({"row_i": 16}, r":2: patch \(row_i,col_i\)=\(16,2\) is outside the 16x16 grid"),
    ({"col_j": -1}, r":2: patch \(row_j,col_j\)=\(3,-1\) is outside"),
    ({"label": 2}, r":2: label '2' is not 0 or 1"),
    ({"image_path": "images/cup_09_view0.jpg", "object_id": "cup_09"}, r":2: unknown image"),
    ({"row_j": "x"}, r":2: row_j 'x' is not an integer"),
    ({"pair_uncertainty": "high"}, r":2: pair_uncertainty 'high' is not a number"),
    ({"object_id": "knife_02"}, r":2: object_id 'knife_02' does not match image"),
    ({"row_j": 1, "col_j": 2}, r":2: pair compares a patch with itself"),
    # ASCII digits only (int() reads '1_0' as 10 and the Arabic-Indic '٣' as 3)
    ({"row_i": "1_0"}, r":2: row_i '1_0' is not an integer"),
    ({"col_j": "٣"}, r":2: col_j '٣' is not an integer"),
    ({"query_index": "１"}, r":2: query_index '１' is not an integer"),
    ({"row_j": "+3"}, r":2: row_j '\+3' is not an integer"),
    ({"pair_uncertainty": "0_5"}, r":2: pair_uncertainty '0_5' is not a number"),
    ({"pool_mean_uncertainty": "٠.٥"}, r":2: pool_mean_uncertainty '٠.٥' is not a number"),
    ({"pair_uncertainty": "inf"}, r":2: pair_uncertainty 'inf' is not a number"),
])
def test_preference_rules(tmp_path, change, message):
    path = write(tmp_path / "p.csv", PREFERENCE_COLUMNS, [pref(**change)])
    with pytest.raises(DataError, match=message) as info:
        read_preferences(path, GRID, IMAGES)
    assert str(info.value).startswith(f"{path}:2: ")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("rater", ["an\nn", "a\x07", "ann\u200b"])
def test_a_rater_id_with_a_control_character_is_refused(tmp_path, rater):
    """A newline inside a quoted rater_id cell (was: accepted as a rater of its own)."""
    path = write(tmp_path / "p.csv", PREFERENCE_COLUMNS, [pref(rater_id=rater)])
    bad = next(c for c in rater if c not in "anb")
    with pytest.raises(DataError, match=re.escape(
            f"rater_id {rater!r} has the control character {bad!r}")) as info:
        read_preferences(path, GRID, IMAGES)
    assert "\n" not in str(info.value)
    path = write(tmp_path / "l.csv", LABEL_COLUMNS, [label(rater_id=rater)])
    with pytest.raises(DataError, match="has the control character"):
        read_labels(path, GRID, IMAGES)


def test_missing_columns_and_duplicates(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("image_path,object_id,row_i\nimages/mug_01_view0.jpg,mug_01,1\n")
    with pytest.raises(DataError, match=r"p.csv:1: missing column\(s\) col_i, row_j"):
        read_preferences(path, GRID, IMAGES)
    write(path, PREFERENCE_COLUMNS, [pref(), pref(row_i=5)])
    with pytest.raises(DataError, match=r":3: duplicate row: rater 'ann' query_index 0 "
                                        r"already on line 2"):
        read_preferences(path, GRID, IMAGES)
    write(path, LABEL_COLUMNS, [label(), label(label=0)])
    with pytest.raises(DataError, match=r":3: duplicate row: patch \(0,0\)"):
        read_labels(path, GRID, IMAGES)
    write(path, SPLIT_COLUMNS, [{"object_id": "a_1", "split": "eval"},
                                {"object_id": "a_1", "split": "eval"}])
    with pytest.raises(DataError, match=r":3: duplicate row: object 'a_1'"):
        read_splits(path)
    path.write_text("")
    with pytest.raises(DataError, match=r":1: empty file"):
        read_splits(path)
    with pytest.raises(DataError, match=r"nope.csv: no such file"):
        read_splits(tmp_path / "nope.csv")
    path.write_text("object_id,split\na_1,train,extra\n")
    with pytest.raises(DataError, match=r":2: expected 2 fields"):
        read_splits(path)


@pytest.mark.parametrize(("change", "message"), [
    ({"split": "test"}, r":2: split 'test' is not train or eval"),
    ({"row": 40}, r":2: patch \(row,col\)=\(40,0\) is outside"),
    ({"label": "yes"}, r":2: label 'yes' is not 0 or 1"),
    ({"image_path": "images/bowl_03_view0.jpg", "object_id": "bowl_03"}, r":2: unknown image"),
    ({"col": "1.5"}, r":2: col '1.5' is not an integer"),
    ({"row": "1_0"}, r":2: row '1_0' is not an integer"),
    ({"col": "٣"}, r":2: col '٣' is not an integer"),
    ({"rater_id": "a\tb"}, r":2: rater_id 'a\\tb' has the control character '\\t'"),
])
def test_label_rules(tmp_path, change, message):
    path = write(tmp_path / "l.csv", LABEL_COLUMNS, [label(**change)])
    with pytest.raises(DataError, match=message):
        read_labels(path, GRID, IMAGES)


def test_grid_is_the_callers(tmp_path):
    path = write(tmp_path / "l.csv", LABEL_COLUMNS, [label(row=20, col=31)])
    assert read_labels(path, (32, 32), IMAGES)[0].row == 20
    with pytest.raises(DataError, match="outside the 16x16 grid"):
        read_labels(path, GRID, IMAGES)


def test_appender_header_fsync_and_resume(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "prefs.csv"
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    assert next_query_index(path, "ann") == 0
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref())
        log.append(Preference(**pref(query_index=1)))
        assert len(read_preferences(path, GRID, IMAGES)) == 2   # on disk before close
    assert len(synced) == 3   # header + one per row
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:   # existing: no second header
        log.append(pref(rater_id="bob", query_index=7))
    assert path.read_text().count("image_path") == 1
    assert next_query_index(path, "ann") == 2
    assert next_query_index(path, "bob") == 8
    assert next_query_index(path, "carol") == 0


def test_one_appender_per_file_at_a_time(tmp_path):
    """A second writer (another collect or serve) is refused in one line while the first
    holds the file, and touches nothing; once the first closes, it may open. A file whose
    header is wrong leaves the lock free."""
    path = tmp_path / "prefs.csv"
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref())
        before = path.read_bytes()
        with pytest.raises(DataError, match=re.escape(
                f"{path}: another collect or serve is writing it: one at a time")):
            CsvAppender(path, PREFERENCE_COLUMNS)
        log.append(pref(query_index=1))
        assert path.read_bytes().startswith(before)
    with pytest.raises(DataError, match="header"):
        CsvAppender(path, LABEL_COLUMNS)
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref(query_index=2))
    assert [p.query_index for p in read_preferences(path, GRID, IMAGES)] == [0, 1, 2]


def test_appender_cuts_a_partial_line_and_checks_header(tmp_path):
    path = tmp_path / "prefs.csv"
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref())
    with open(path, "a") as handle:
        handle.write("images/mug_01_view0.jpg,mug_01,1,")   # a crash mid-row
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref(query_index=1))
    assert [p.query_index for p in read_preferences(path, GRID, IMAGES)] == [0, 1]
    with pytest.raises(DataError, match=r"prefs.csv:1: header .* is not"):
        CsvAppender(path, LABEL_COLUMNS)
    with CsvAppender(path, PREFERENCE_COLUMNS) as log, \
            pytest.raises(DataError, match="lacks column"):
        log.append({"image_path": "x"})


@pytest.mark.parametrize("columns", [PREFERENCE_COLUMNS, PREFERENCE_COLUMNS + CROSS_COLUMNS])
def test_appender_drops_a_last_row_torn_inside_its_last_field(tmp_path, caplog, columns):
    """A crash that cuts the last row inside its last field leaves the right field count
    (was: kept as a whole row, so train and serve refused the file at that row); an old
    11-column file's truncated last value likewise. Whole lines only: it is dropped."""
    path = tmp_path / "prefs.csv"
    write_csv_atomic(path, columns, [pref(**dict.fromkeys(columns[11:], ""))])
    whole = path.read_bytes()
    torn = dict(pref(query_index=1), image_path_j="images/mug_03_view0.jpg",
                object_id_j="mug_03") if len(columns) > 11 else pref(query_index=1)
    line = ",".join(str(torn[c]) for c in columns).encode()
    path.write_bytes(whole + line[:-2])   # ...,mug_ / ...,0.
    assert len(line[:-2].split(b",")) == len(columns)
    with caplog.at_level("WARNING", logger="affordance_ros.learn.csvfiles"), \
            CsvAppender(path, PREFERENCE_COLUMNS) as log:
        log.append(pref(query_index=2))
    assert f"{path}:3: dropped an incomplete last line ({len(line) - 2} bytes" in caplog.text
    assert [p.query_index for p in read_preferences(path, GRID, IMAGES)] == [0, 2]
    assert path.read_bytes().startswith(whole)


def test_appender_drops_a_whole_last_row_without_newline_with_a_warning(tmp_path, caplog):
    """Nothing tells a row an editor saved without its newline from one a crash cut in its
    last field: the warning names it, to be added again."""
    path = tmp_path / "object_split.csv"
    path.write_text("object_id,split\nmug_01,train\nmug_02,eval")   # an editor's save
    with caplog.at_level("WARNING", logger="affordance_ros.learn.csvfiles"), \
            CsvAppender(path, SPLIT_COLUMNS) as log:
        log.append({"object_id": "knife_03", "split": "train"})
    assert read_splits(path) == {"mug_01": "train", "knife_03": "train"}
    assert f"{path}:3: dropped an incomplete last line (11 bytes: b'mug_02,eval'); a whole " \
           "row saved without its newline must be added again" in caplog.text
    header_only = tmp_path / "header.csv"
    header_only.write_text("object_id,split")
    with CsvAppender(header_only, SPLIT_COLUMNS) as log:
        log.append({"object_id": "mug_01", "split": "eval"})
    assert header_only.read_text() == "object_id,split\nmug_01,eval\n"


def test_appender_warns_naming_the_dropped_bytes(tmp_path, caplog):
    path = tmp_path / "object_split.csv"
    path.write_text('object_id,split\nmug_01,train\nmug_02')
    with caplog.at_level("WARNING", logger="affordance_ros.learn.csvfiles"), \
            CsvAppender(path, SPLIT_COLUMNS) as log:
        log.append({"object_id": "knife_03", "split": "train"})
    assert read_splits(path) == {"mug_01": "train", "knife_03": "train"}
    assert f"{path}:3: dropped an incomplete last line (6 bytes: b'mug_02')" in caplog.text
    path.write_text('object_id,split\nmug_01,"tr')   # two fields, but a quote left open
    with caplog.at_level("WARNING", logger="affordance_ros.learn.csvfiles"), \
            CsvAppender(path, SPLIT_COLUMNS):
        pass
    assert path.read_text() == "object_id,split\n" and ":2: dropped" in caplog.text
    path.write_text("object_i")
    with pytest.raises(DataError, match=r"object_split.csv:1: header line is incomplete"):
        CsvAppender(path, SPLIT_COLUMNS)
    path.write_text("image_path,label")   # a whole line, but the wrong header: untouched
    with pytest.raises(DataError, match=r":1: header image_path,label is not"):
        CsvAppender(path, SPLIT_COLUMNS)
    assert path.read_text() == "image_path,label"


def test_short_row_is_an_error_naming_the_line(tmp_path):
    path = tmp_path / "object_split.csv"
    path.write_text("object_id,split,notes\nmug_01,train,round\nmug_02,eval\n")
    with pytest.raises(DataError, match=r"object_split.csv:3: expected 3 fields, got 2$"):
        read_splits(path)
    path.write_text("object_id,split,notes\nmug_01\n")   # a required value missing too
    with pytest.raises(DataError, match=r"object_split.csv:2: expected 3 fields, got 1$"):
        read_splits(path)
    path.write_text("object_id,split\nmug_01,train,a,b\n")
    with pytest.raises(DataError, match=r":2: expected 2 fields, got 4$"):
        read_splits(path)
    path.write_text("object_id,split,notes\nmug_01,train,\n")   # an empty optional cell
    assert read_splits(path) == {"mug_01": "train"}


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    path = write(tmp_path / "s.csv", SPLIT_COLUMNS, [{"object_id": "a_1", "split": "train"}])
    before = path.read_text()

    def rows():
        yield {"object_id": "b_2", "split": "eval"}
        raise RuntimeError("crash while writing")

    with pytest.raises(RuntimeError):
        write_csv_atomic(path, SPLIT_COLUMNS, rows())
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]   # no temp left
    assert read_splits(path) == {"a_1": "train"}


def test_a_byte_order_mark_is_not_part_of_the_first_column(tmp_path):
    path = write(tmp_path / "p.csv", PREFERENCE_COLUMNS, [pref()])
    path.write_bytes(codecs.BOM_UTF8 + path.read_bytes())   # as spreadsheet programs save
    assert [p.image_path for p in read_preferences(path, GRID, IMAGES)] == \
        ["images/mug_01_view0.jpg"]
    assert next_query_index(path, "ann") == 1
    with CsvAppender(path, PREFERENCE_COLUMNS) as log:   # the header check sees past it
        log.append(pref(query_index=1))
    assert [p.query_index for p in read_preferences(path, GRID, IMAGES)] == [0, 1]


@pytest.mark.parametrize("bom", [b"", codecs.BOM_UTF8])
def test_bytes_that_are_not_utf8_name_the_line(tmp_path, bom):
    path = write(tmp_path / "s.csv", SPLIT_COLUMNS, [{"object_id": "mug_01", "split": "train"},
                                                     {"object_id": "cafe_01", "split": "eval"}])
    path.write_bytes(bom + path.read_bytes().replace(b"cafe", b"caf\xe9"))   # Latin-1 e-acute
    message = rf"^{re.escape(str(path))}:3: bytes b'\\xe9' are not UTF-8 \(save the file as "
    message += r"UTF-8\)$"
    with pytest.raises(DataError, match=message):
        read_splits(path)
    with pytest.raises(DataError, match=message):
        CsvAppender(path, SPLIT_COLUMNS)


def test_an_old_preferences_file_loads_and_appends_unchanged(tmp_path):
    data = cross_dir(tmp_path)
    write(data.preferences_path, PREFERENCE_COLUMNS, [pref()])
    before = data.preferences_path.read_bytes()
    with CsvAppender(data.preferences_path, PREFERENCE_COLUMNS) as log:
        log.append(Preference(**pref(query_index=1)))
    after = data.preferences_path.read_bytes()
    assert after.startswith(before)
    assert after[len(before):] == b"images/mug_01_view0.jpg,mug_01,1,2,3,4,1,ann,1,0.5,0.25\n"
    rows = data.preferences()
    assert [p.image_j for p in rows] == ["images/mug_01_view0.jpg"] * 2
    assert rows[0] == Preference(**pref())


def test_a_cross_image_row_adds_the_columns_to_an_old_file_keeping_every_row(tmp_path):
    data = cross_dir(tmp_path)
    write(data.preferences_path, PREFERENCE_COLUMNS, [pref(), pref(query_index=1)])
    with CsvAppender(data.preferences_path, PREFERENCE_COLUMNS) as log:
        log.append(cross(query_index=2))
        log.append(Preference(**pref(query_index=3)))
    lines = data.preferences_path.read_text().splitlines()
    assert lines[0] == ",".join(PREFERENCE_COLUMNS) + ",image_path_j,object_id_j"
    assert lines[1].endswith(",0.5,0.25,,") and lines[4].endswith(",0.5,0.25,,")
    assert lines[3].endswith(",images/knife_03_view0.jpg,knife_03")
    rows = data.preferences()
    assert rows == [Preference(**pref()), Preference(**pref(query_index=1)),
                    cross(query_index=2), Preference(**pref(query_index=3))]
    assert rows[2].image_j == "images/knife_03_view0.jpg" and rows[2].object_j == "knife_03"
    with CsvAppender(data.preferences_path, PREFERENCE_COLUMNS) as log:   # reopens the new
        log.append(cross(query_index=4))
    assert len(data.preferences()) == 5


@pytest.mark.parametrize("change, message", [
    (dict(image_path_j="images/cup_09_view0.jpg", object_id_j="cup_09"),
     r":2: unknown image_path_j 'images/cup_09_view0.jpg'"),
    (dict(image_path_j="images/knife_02_view0.jpg", object_id_j="knife_02"),
     r":2: image_path_j 'images/knife_02_view0.jpg' is in the eval split, image_path in the "
     r"train split"),
    (dict(image_path_j="images/mug_01_view0.jpg", object_id_j="knife_03"),
     r":2: object_id_j 'knife_03' does not match image_path_j 'images/mug_01_view0.jpg' "
     r"\(object 'mug_01'\)"),
    (dict(object_id_j="mug_01"), r":2: object_id_j 'mug_01' does not match image_path_j"),
    (dict(row_j=16), r":2: patch \(row_j,col_j\)=\(16,4\) is outside the 16x16 grid"),
    (dict(image_path_j=""), r":2: object_id_j 'knife_03' without image_path_j"),
])
def test_cross_image_rules(tmp_path, change, message):
    data = cross_dir(tmp_path)
    row = pref(**{"image_path_j": "images/knife_03_view0.jpg", "object_id_j": "knife_03",
                  **change})
    write(data.preferences_path, PREFERENCE_COLUMNS + CROSS_COLUMNS, [row])
    with pytest.raises(DataError, match=message) as info:
        data.preferences()
    assert str(info.value).startswith(f"{data.preferences_path}:2: ")


def test_a_patch_against_itself_only_across_images(tmp_path):
    data = cross_dir(tmp_path)
    columns = PREFERENCE_COLUMNS + CROSS_COLUMNS
    write(data.preferences_path, columns, [pref(row_j=1, col_j=2, object_id_j="knife_03",
                                                image_path_j="images/knife_03_view0.jpg")])
    assert data.preferences()[0].unordered_pair[0][1:] == (1, 2)
    write(data.preferences_path, columns, [pref(row_j=1, col_j=2, object_id_j="mug_01",
                                                image_path_j="images/mug_01_view0.jpg")])
    with pytest.raises(DataError, match=":2: pair compares a patch with itself"):
        data.preferences()


def test_cross_columns_come_together(tmp_path):
    data = cross_dir(tmp_path)
    write(data.preferences_path, PREFERENCE_COLUMNS + CROSS_COLUMNS[:1],
          [pref(image_path_j="")])
    with pytest.raises(DataError, match=":1: column\\(s\\) image_path_j without object_id_j"):
        data.preferences()


def test_a_row_is_refused_where_the_file_has_no_column_for_its_image_j(tmp_path):
    path = tmp_path / "p.csv"
    with CsvAppender(path, PREFERENCE_COLUMNS, optional=()) as log:
        with pytest.raises(DataError, match="row has image_path_j, object_id_j, which the "
                                            "file has no column for"):
            log.append(cross())
    assert path.read_text() == ",".join(PREFERENCE_COLUMNS) + "\n"


def test_a_header_rewrite_that_fails_keeps_the_appender_writing(tmp_path, monkeypatch):
    """A full disk while the cross-image columns are added: that row fails, the file is as
    it was, and the next row within one image is still written."""
    data = cross_dir(tmp_path)
    write(data.preferences_path, PREFERENCE_COLUMNS, [pref()])

    def full_disk(*_args, **_kwargs):
        raise OSError(28, "No space left on device")

    with CsvAppender(data.preferences_path, PREFERENCE_COLUMNS) as log:
        with monkeypatch.context() as patch:
            patch.setattr("affordance_ros.learn.csvfiles.atomic_open", full_disk)
            with pytest.raises(OSError, match="No space"):
                log.append(cross(query_index=1))
        log.append(Preference(**pref(query_index=2)))
        log.append(cross(query_index=3))
    assert [(p.query_index, p.image_j) for p in data.preferences()] == [
        (0, "images/mug_01_view0.jpg"), (2, "images/mug_01_view0.jpg"),
        (3, "images/knife_03_view0.jpg")]


def test_shared_appender_writes_one_row_at_a_time(tmp_path, monkeypatch):
    """Two threads appending at once never have a write in flight together."""
    log = SharedAppender(tmp_path / "p.csv", PREFERENCE_COLUMNS)
    inside, overlaps = [0], []
    real_fsync = os.fsync

    def slow_fsync(fd):
        inside[0] += 1
        overlaps.append(inside[0])
        time.sleep(0.002)
        real_fsync(fd)
        inside[0] -= 1

    monkeypatch.setattr(os, "fsync", slow_fsync)
    row = dict.fromkeys(PREFERENCE_COLUMNS, "1")
    threads = [threading.Thread(target=lambda: [log.append(row) for _ in range(20)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()                       # a session ending leaves the file open
    log.append(row)
    log.close_shared()
    assert max(overlaps) == 1
    assert len((tmp_path / "p.csv").read_text().splitlines()) == 1 + 81
