"""The typed dicts of codimad.protocol against the server: what a live server
answers (both transports, and the JSON reset/step bodies over HTTP) and its
OpenAPI document. A key added, dropped or renamed on either side fails here."""

from __future__ import annotations

import types
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints, is_typeddict

import requests

from codimad import Transport
from codimad.protocol import (
    AutoresetMode,
    BatchInfo,
    BoxSpace,
    CreateBatch,
    DType,
    EpisodeInfoDict,
    JsonResetAnswer,
    JsonStepAnswer,
    JsonTensor,
    LimitsInfo,
    ServerInfo,
    TaskInfo,
    TaskName,
    TaskRequestName,
    TasksAnswer,
    ViewName,
    ViewSpec,
)


def check(tp: Any, value: Any, where: str) -> None:
    """Asserts that the decoded JSON ``value`` is exactly of type ``tp``.

    A typed dict must have all of its required keys and no undeclared one;
    values are checked recursively (lists, dicts, unions, literals, scalars).
    """
    if is_typeddict(tp):
        assert isinstance(value, dict), f"{where}: {value!r} is not an object"
        required, optional = set(tp.__required_keys__), set(tp.__optional_keys__)
        keys = set(value)
        assert required <= keys <= required | optional, (
            f"{where}: keys are not those of {tp.__name__}: missing {sorted(required - keys)}, "
            f"undeclared {sorted(keys - required - optional)}"
        )
        hints = get_type_hints(tp)
        for k in sorted(keys):
            check(hints[k], value[k], f"{where}.{k}")
        return
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        assert value in args, f"{where}: {value!r} is not one of {args}"
    elif origin in (Union, types.UnionType):
        errors = []
        for arg in args:
            try:
                check(arg, value, where)
                return
            except AssertionError as e:
                errors.append(str(e))
        raise AssertionError(f"{where}: matches none of {tp}: {errors}")
    elif origin is list:
        assert isinstance(value, list), f"{where}: {value!r} is not a list"
        for i, v in enumerate(value):
            check(args[0], v, f"{where}[{i}]")
    elif origin is dict:
        assert isinstance(value, dict), f"{where}: {value!r} is not an object"
        for k, v in value.items():
            assert isinstance(k, str)
            check(args[1], v, f"{where}[{k!r}]")
    elif tp is Any:
        pass
    elif tp is type(None):
        assert value is None, f"{where}: {value!r} is not null"
    elif tp is float:
        assert isinstance(value, (int, float)) and not isinstance(value, bool), where
    elif tp is int:
        assert isinstance(value, int) and not isinstance(value, bool), f"{where}: {value!r}"
    elif tp in (str, bool):
        assert isinstance(value, tp), f"{where}: {value!r} is not {tp.__name__}"
    else:
        raise AssertionError(f"{where}: check() does not know {tp!r}")


def _all_keys(tp: Any) -> set[str]:
    return set(tp.__required_keys__) | set(tp.__optional_keys__)


def test_transport_answers_match_the_protocol_types(transport: Transport) -> None:
    check(ServerInfo, transport.server_info(), "server_info()")
    tasks = transport.tasks()
    check(list[TaskInfo], tasks, "tasks()")
    # Every task, so every variant of config.task is checked.
    assert sorted(t["name"] for t in tasks) == sorted(get_args(TaskName))
    for task in get_args(TaskName):
        # Every key CreateBatch declares: the server refuses unknown ones.
        request: CreateBatch = {
            "task": task,
            "num_envs": 2,
            "n_robots": 2,
            "seed": 3,
            "views": list(get_args(ViewName)),
            "autoreset": "same_step",
            "obs_encoding": "packed",
            "config": {"common": {"horizon": 7}},
        }
        assert set(request) == _all_keys(CreateBatch)
        info = transport.create(request)
        try:
            check(BatchInfo, info, f"create({task!r})")
            assert info["config"]["common"]["horizon"] == 7 and info["n_robots"] == 2
            check(BatchInfo, transport.session_info(info["session_id"]), "session_info()")
        finally:
            transport.close_session(info["session_id"])
    # The smallest request: the optional keys really are optional.
    info = transport.create({"task": "coverage", "num_envs": 1})
    try:
        check(BatchInfo, info, "create(minimal)")
    finally:
        transport.close_session(info["session_id"])


def test_json_bodies_match_the_protocol_types(server_url: str) -> None:
    with requests.Session() as http:
        http.headers["Accept"] = "application/json"
        r = http.get(f"{server_url}/v1/tasks", timeout=10)
        check(TasksAnswer, r.json(), "GET /v1/tasks")
        request: CreateBatch = {
            "task": "pursuit",
            "num_envs": 2,
            "views": ["student", "state"],
            "autoreset": "same_step",
            "config": {"common": {"horizon": 2}},
        }
        r = http.post(f"{server_url}/v1/sessions", json=request, timeout=10)
        assert r.status_code < 300, r.text
        sid = r.json()["session_id"]
        base = f"{server_url}/v1/sessions/{sid}"
        try:
            r = http.post(f"{base}/reset", json={"seeds": [1, 2]}, timeout=10)
            check(JsonResetAnswer, r.json(), "reset")
            ended = False
            for _ in range(2):  # horizon 2: the second step ends both episodes
                r = http.post(f"{base}/step", json={"actions": [[[0.0, 0.0]] * 3] * 2}, timeout=10)
                body = r.json()
                check(JsonStepAnswer, body, "step")
                ended = ended or any(i is not None for i in body["final_info"])
            assert ended and body["final_obs"], "no episode ended: final_info/final_obs unchecked"
        finally:
            http.delete(base, timeout=10)


def test_protocol_types_match_the_openapi_document(server_url: str) -> None:
    doc = requests.get(f"{server_url}/v1/openapi.json", timeout=10).json()
    schemas = doc["components"]["schemas"]
    objects: dict[str, tuple[Any, Any]] = {
        "ViewSpec": (ViewSpec, schemas["ViewSpec"]),
        "BoxSpace": (BoxSpace, schemas["BoxSpace"]),
        "CreateBatch": (CreateBatch, schemas["CreateBatch"]),
        "BatchInfo": (BatchInfo, schemas["BatchInfo"]),
        "TaskInfo": (TaskInfo, schemas["TaskInfo"]),
        "ServerInfo": (ServerInfo, schemas["ServerInfo"]),
        "ServerInfo.limits": (LimitsInfo, schemas["ServerInfo"]["properties"]["limits"]),
        "EpisodeInfo": (EpisodeInfoDict, schemas["EpisodeInfo"]),
        "Tensor": (JsonTensor, schemas["Tensor"]),
        "ResetResponse": (JsonResetAnswer, schemas["ResetResponse"]),
        "StepResponse": (JsonStepAnswer, schemas["StepResponse"]),
    }
    for name, (tp, schema) in objects.items():
        assert set(schema["properties"]) == _all_keys(tp), f"{name} vs {tp.__name__}"
        if "required" in schema:
            assert set(schema["required"]) == set(tp.__required_keys__), name
    enums: dict[str, tuple[Any, Any]] = {
        "View": (ViewName, schemas["View"]),
        "Autoreset": (AutoresetMode, schemas["Autoreset"]),
        "CreateBatch.task": (TaskRequestName, schemas["CreateBatch"]["properties"]["task"]),
        "ViewSpec.dtype": (DType, schemas["ViewSpec"]["properties"]["dtype"]),
        "BoxSpace.dtype": (DType, schemas["BoxSpace"]["properties"]["dtype"]),
    }
    for name, (tp, schema) in enums.items():
        assert sorted(schema["enum"]) == sorted(get_args(tp)), name
