"""Foxglove's well-known message schemas that the run log writes, as JSON schemas
(``SCHEMAS``, by name): ``foxglove.FrameTransform``, ``RawImage``, ``CameraCalibration``,
``PointCloud``, ``SceneUpdate`` and ``Log``, field for field as Foxglove publishes them
(timestamps ``{sec, nsec}``, bytes as base64 strings, enums as integers). No JAX import.
"""

from __future__ import annotations


def _num() -> dict:
    return {"type": "number"}


def _int(minimum: int | None = 0) -> dict:
    return {"type": "integer"} if minimum is None else {"type": "integer", "minimum": minimum}


def _str() -> dict:
    return {"type": "string"}


def _bytes() -> dict:
    return {"type": "string", "contentEncoding": "base64"}


def _obj(title: str, **props: dict) -> dict:
    return {"title": title, "type": "object", "properties": props}


def _arr(items: dict, n: int | None = None) -> dict:
    a: dict = {"type": "array", "items": items}
    if n is not None:
        a.update(minItems=n, maxItems=n)
    return a


def _enum(title: str, *names: str) -> dict:
    return {"title": title, "oneOf": [{"title": s, "const": i} for i, s in enumerate(names)]}


def _time(duration: bool = False) -> dict:
    sec = _int(None) if duration else _int()
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    return {"type": "object", "title": "duration" if duration else "time", "properties": {
        "sec": sec, "nsec": nsec}}  # fmt: skip


def _vec3() -> dict:
    return _obj("foxglove.Vector3", x=_num(), y=_num(), z=_num())


def _point3() -> dict:
    return _obj("foxglove.Point3", x=_num(), y=_num(), z=_num())


def _quat() -> dict:
    return _obj("foxglove.Quaternion", x=_num(), y=_num(), z=_num(), w=_num())


def _pose() -> dict:
    return _obj("foxglove.Pose", position=_vec3(), orientation=_quat())


def _color() -> dict:
    return _obj("foxglove.Color", r=_num(), g=_num(), b=_num(), a=_num())


def _scene_entity() -> dict:
    prim = lambda name, **p: _obj(f"foxglove.{name}", pose=_pose(), **p)  # noqa: E731
    line_type = _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST")
    return _obj(
        "foxglove.SceneEntity",
        timestamp=_time(),
        frame_id=_str(),
        id=_str(),
        lifetime=_time(duration=True),
        frame_locked={"type": "boolean"},
        metadata=_arr(_obj("foxglove.KeyValuePair", key=_str(), value=_str())),
        arrows=_arr(
            prim(
                "ArrowPrimitive",
                shaft_length=_num(),
                shaft_diameter=_num(),
                head_length=_num(),
                head_diameter=_num(),
                color=_color(),
            )
        ),
        cubes=_arr(prim("CubePrimitive", size=_vec3(), color=_color())),
        spheres=_arr(prim("SpherePrimitive", size=_vec3(), color=_color())),
        cylinders=_arr(
            prim(
                "CylinderPrimitive",
                size=_vec3(),
                bottom_scale=_num(),
                top_scale=_num(),
                color=_color(),
            )
        ),
        lines=_arr(
            {
                "title": "foxglove.LinePrimitive",
                "type": "object",
                "properties": {
                    "type": line_type,
                    "pose": _pose(),
                    "thickness": _num(),
                    "scale_invariant": {"type": "boolean"},
                    "points": _arr(_point3()),
                    "color": _color(),
                    "colors": _arr(_color()),
                    "indices": _arr(_int()),
                },
            }
        ),
        triangles=_arr(
            prim(
                "TriangleListPrimitive",
                points=_arr(_point3()),
                color=_color(),
                colors=_arr(_color()),
                indices=_arr(_int()),
            )
        ),
        texts=_arr(
            prim(
                "TextPrimitive",
                billboard={"type": "boolean"},
                font_size=_num(),
                scale_invariant={"type": "boolean"},
                color=_color(),
                text=_str(),
            )
        ),
        models=_arr(
            prim(
                "ModelPrimitive",
                scale=_vec3(),
                color=_color(),
                override_color={"type": "boolean"},
                url=_str(),
                media_type=_str(),
                data=_bytes(),
            )
        ),
    )


def _well_known() -> dict[str, dict]:
    deletion = _obj(
        "foxglove.SceneEntityDeletion",
        timestamp=_time(),
        type=_enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"),
        id=_str(),
    )
    numeric = _enum(
        "foxglove.NumericType",
        *("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64"),
    )
    out = {
        "foxglove.FrameTransform": _obj(
            "foxglove.FrameTransform",
            timestamp=_time(),
            parent_frame_id=_str(),
            child_frame_id=_str(),
            translation=_vec3(),
            rotation=_quat(),
        ),
        "foxglove.RawImage": _obj(
            "foxglove.RawImage",
            timestamp=_time(),
            frame_id=_str(),
            width=_int(),
            height=_int(),
            encoding=_str(),
            step=_int(),
            data=_bytes(),
        ),
        "foxglove.CameraCalibration": _obj(
            "foxglove.CameraCalibration",
            timestamp=_time(),
            frame_id=_str(),
            width=_int(),
            height=_int(),
            distortion_model=_str(),
            D=_arr(_num()),
            K=_arr(_num(), 9),
            R=_arr(_num(), 9),
            P=_arr(_num(), 12),
        ),
        "foxglove.PointCloud": _obj(
            "foxglove.PointCloud",
            timestamp=_time(),
            frame_id=_str(),
            pose=_pose(),
            point_stride=_int(),
            fields=_arr(
                _obj("foxglove.PackedElementField", name=_str(), offset=_int(), type=numeric)
            ),
            data=_bytes(),
        ),
        "foxglove.SceneUpdate": _obj(
            "foxglove.SceneUpdate", deletions=_arr(deletion), entities=_arr(_scene_entity())
        ),
        "foxglove.Log": _obj(
            "foxglove.Log",
            timestamp=_time(),
            level=_enum(
                "foxglove.LogLevel", "UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"
            ),
            message=_str(),
            name=_str(),
            file=_str(),
            line=_int(),
        ),
    }
    for name, s in out.items():
        s["$comment"] = "Foxglove's well-known schema (https://docs.foxglove.dev), JSON encoding"
        assert s["title"] == name
    return out


SCHEMAS: dict[str, dict] = _well_known()


__all__ = ["SCHEMAS"]
