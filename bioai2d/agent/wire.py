"""The OpenAI chat-completions wire format, without I/O: request bodies in, message content out.

One format serves ChatGPT and the local servers that copy it (llama.cpp's
``llama-server``, vLLM, Ollama's ``/v1``): ``POST {base_url}/chat/completions``
with ``{"model", "messages", "response_format", ...}``, answered by
``{"choices": [{"message": {"content": "..."}}], "usage": {...}}``.

``output`` picks how the JSON reply is requested: ``json_schema`` (structured
output; OpenAI, llama.cpp, vLLM, recent Ollama), ``json_object`` (JSON mode,
for servers without schemas) or ``none`` (the prompt alone asks for JSON).
"""

from __future__ import annotations

import json
from typing import Any, Literal

from .prompt import reply_schema
from .reply import ReplyError

OutputMode = Literal["json_schema", "json_object", "none"]


def chat_request(
    model: str,
    messages: list[dict[str, str]],
    output: OutputMode = "json_schema",
    temperature: float | None = 0.2,
    max_tokens: int | None = 400,
    strict: bool = True,
    seed: int | None = None,
) -> dict[str, Any]:
    body: dict[str, Any] = {"model": model, "messages": messages}
    if temperature is not None:
        body["temperature"] = temperature
    if max_tokens is not None:
        body["max_tokens"] = max_tokens
    if seed is not None:
        body["seed"] = seed
    if output == "json_schema":
        body["response_format"] = {
            "type": "json_schema",
            "json_schema": {"name": "robot_dog_reply", "strict": strict, "schema": reply_schema()},
        }
    elif output == "json_object":
        body["response_format"] = {"type": "json_object"}
    return body


def completion_content(body: bytes | str) -> tuple[str, dict[str, Any]]:
    """(the first choice's message content, the usage block) of a response body; ReplyError if unusable."""
    try:
        data = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReplyError(f"response body is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ReplyError("response body is not a JSON object")
    if "error" in data and not data.get("choices"):
        err = data["error"]
        msg = err.get("message") if isinstance(err, dict) else err
        raise ReplyError(f"server error: {msg}")
    choices = data.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        raise ReplyError("response has no choices")
    msg = choices[0].get("message")
    if not isinstance(msg, dict):
        raise ReplyError("response choice has no message")
    if msg.get("refusal"):
        raise ReplyError(f"the model refused: {msg['refusal']}")
    content = msg.get("content")
    if not isinstance(content, str) or not content.strip():
        raise ReplyError("response message has no content")
    usage = data.get("usage") if isinstance(data.get("usage"), dict) else {}
    return content, usage
