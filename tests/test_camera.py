"""Camera files: BOP camera.json and its one-line errors."""

import pytest


@pytest.mark.parametrize("content, words", [
    ('{"cam_K": [1, 2, 3], "width": 640, "height": 480}', ["cam_K", "9 numbers"]),
    ("not json", ["not a readable JSON camera file"]),
    ("[1, 2]", ["expected a JSON object"]),
    ('{"fx": 500, "fy": 500, "cx": 320}', ["lacks", "cy", "width"]),
])
def test_camera_file_errors_are_one_line_input_errors(tmp_path, content, words):
    from tmpl.camera import load_camera
    from tmpl.errors import InputError

    path = tmp_path / "cam.json"
    path.write_text(content)
    with pytest.raises(InputError) as e:
        load_camera(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path)) and all(w in msg for w in words), msg
