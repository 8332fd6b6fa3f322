"""What the OpenAPI document says about the bodies and refusals that routes read and render themselves.

/predict and the KServe infer routes parse their own bodies (so refusals carry the protocol's codes,
rendered each API's way), which FastAPI cannot see: these helpers declare them, so that clients
generated from /openapi.json are right (tests/service/test_service_fuzz.py checks it with schemathesis).
"""

from __future__ import annotations

from pydantic import BaseModel


def inline_defs(schema: dict) -> dict:
    """A pydantic model's JSON schema with its `$defs` inlined: in an OpenAPI document a `#/$defs/...`
    reference resolves against the document's root, where there is none."""
    defs = schema.get("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return resolve(defs[ref.removeprefix("#/$defs/")])
            return {key: resolve(value) for key, value in node.items() if key != "$defs"}
        if isinstance(node, list):
            return [resolve(item) for item in node]
        return node

    return resolve(schema)


def request_body(model: type[BaseModel], **other_media_types: dict) -> dict:
    """`openapi_extra` for a route that reads its JSON body itself (plus e.g. an octet-stream form)."""
    content = {"application/json": {"schema": inline_defs(model.model_json_schema())}} | {
        media_type: {"schema": schema} for media_type, schema in other_media_types.items()
    }
    return {"requestBody": {"required": True, "content": content}}


def refusals(model: type[BaseModel], why_by_status: dict[int, str]) -> dict:
    """`responses=` for the statuses a route refuses with, each with the same body model."""
    return {status: {"model": model, "description": why} for status, why in why_by_status.items()}
