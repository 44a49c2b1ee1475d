"""API docs: /docs and /redoc work without internet, and the OpenAPI document holds together."""

from __future__ import annotations

import re
from typing import Any

from fastapi.testclient import TestClient


def test_docs_pages_load_only_local_assets(client: TestClient) -> None:
    for page in ("/docs", "/redoc"):
        r = client.get(page, headers={"Authorization": ""})
        assert r.status_code == 200, page
        urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", r.text)
        urls += re.findall(r"""url:\s*['"]([^'"]+)['"]""", r.text)
        assert urls, f"{page} names no asset"
        remote = [u for u in urls if re.match(r"^(https?:)?//", u)]
        assert remote == [], f"{page} loads from the network: {remote}"
        for u in urls:
            if u.startswith("/vendor/"):
                asset = client.get(u)
                assert asset.status_code == 200, u
                assert len(asset.content) > 1000, u


def test_unknown_docs_asset_is_404(client: TestClient) -> None:
    r = client.get("/vendor/docs/../../etc/passwd")
    assert r.status_code == 404
    assert client.get("/vendor/docs/nothing.js").status_code == 404


def _refs(node: Any) -> list[str]:
    if isinstance(node, dict):
        found = [node["$ref"]] if isinstance(node.get("$ref"), str) else []
        return found + [r for v in node.values() for r in _refs(v)]
    if isinstance(node, list):
        return [r for v in node for r in _refs(v)]
    return []


def test_every_openapi_ref_resolves(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    refs = _refs(doc)
    assert len(refs) > 20
    schemas = doc.get("components", {}).get("schemas", {})
    missing = sorted({r for r in refs if r.removeprefix("#/components/schemas/") not in schemas})
    assert missing == [], f"$refs to schemas that the document does not define: {missing}"
