"""The authentication settings every service mixes into its own."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings


class AuthSettings(BaseSettings):
    """Mixed into each service's settings (its own env prefix applies: ``TOD_<SERVICE>_KEYS_FILE``, ...)."""

    keys_file: Path | None = Field(
        default=None, description="key file (tod-keys/1); unset: $TOD_KEYS_FILE, then $TOD_KEYS (inline JSON), "
                                  "then authentication off")
    require_auth: bool | None = Field(
        default=None, description="reject messages without an authenticator (default: true iff keys are configured)")
