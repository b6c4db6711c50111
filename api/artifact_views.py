"""An artifact row as the API answers it (``ArtifactOut``); shared by the artifacts and jobs
routers, which never import each other."""

from __future__ import annotations

from api.schemas import ArtifactOut
from services.db.models import Artifact


def artifact_out(art: Artifact) -> ArtifactOut:
    return ArtifactOut.model_validate(
        {
            **{
                c: getattr(art, c)
                for c in (
                    "id",
                    "name",
                    "kind",
                    "size",
                    "content_type",
                    "job_id",
                    "exemplar_id",
                    "scan_id",
                    "meta",
                    "created_at",
                )
            },
            "sha256": art.key.rsplit("/", 1)[-1],
            "content_url": f"/v1/artifacts/{art.id}/content",
        }
    )
