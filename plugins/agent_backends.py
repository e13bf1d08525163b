"""The agent's stock backends: ``rules`` (embedded, deterministic) and ``openai`` (any chat-completions server).

Registered in the entry-point group ``bioai2d.agent_backends``; the agent stage
names one with its ``backend`` param and passes ``backends.<name>`` as its
params. See ``docs/agent.md``.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path
from typing import Any, ClassVar, Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator

from bioai2d.agent import fusion
from bioai2d.agent.backend import Backend, BackendEnv, BackendError, BackendParams, Request
from bioai2d.agent.policy import backoff_delays
from bioai2d.agent.prompt import build_messages, repair_message
from bioai2d.agent.reply import AgentReply, ReplyError, parse_reply_text
from bioai2d.agent.wire import chat_request, completion_content

from . import agent_http


class RulesBackend(Backend):
    """Bayes fusion of a context prior and the cue's likelihood over the emotion topology; no I/O."""

    name: ClassVar[str] = "rules"
    local: ClassVar[bool] = True

    class Params(BackendParams):
        beta: float = Field(0.6, ge=0, le=5, allow_inf_nan=False,
                            description="strength of the context phrases in the prior (0: context ignored)")
        gesture_weight: float = Field(1.0, ge=0, le=5, allow_inf_nan=False,
                                      description="exponent on P(gesture | sub-emotion) (0: gesture ignored)")
        top_k: int = Field(8, ge=1, le=64, description="sub-emotions reported (the most probable, renormalised)")

    def __init__(self, params: BackendParams, env: BackendEnv):
        super().__init__(params, env)
        p = self.params
        self.fusion = fusion.FusionParams(beta=p.beta, gesture_weight=p.gesture_weight)
        self.stats = {"answers": 0}

    def answer_now(self, request: Request) -> AgentReply:
        self.stats["answers"] += 1
        return fusion.rules_reply(request.context, request.cue, self.fusion, self.params.top_k)


def read_env_file(path: Path) -> dict[str, str]:
    """``KEY=VALUE`` lines (``export``, quotes and ``#`` comments allowed), as systemd/dotenv write them."""
    out: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        k, v = line.removeprefix("export ").split("=", 1)
        v = v.strip()
        if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
            v = v[1:-1]
        out[k.strip()] = v
    return out


class OpenAIBackend(Backend):
    """An OpenAI-compatible chat-completions endpoint: ChatGPT, llama.cpp, vLLM, Ollama."""

    name: ClassVar[str] = "openai"
    local: ClassVar[bool] = False

    class Params(BackendParams):
        base_url: str | None = Field(None, description="e.g. http://127.0.0.1:8080/v1; default: $base_url_env, else https://api.openai.com/v1")
        base_url_env: str = Field("OPENAI_BASE_URL", min_length=1)
        model: str | None = Field(None, description="model name; default: $model_env, else gpt-4o-mini")
        model_env: str = Field("OPENAI_MODEL", min_length=1)
        api_key_env: str = Field("OPENAI_API_KEY", min_length=1, description="environment variable holding the API key")
        api_key_file: str | None = Field(None, description="file whose first line is the API key (relative to the config)")
        env_file: str | None = Field(None, description="KEY=VALUE file consulted for the variables above when the environment lacks them")
        require_api_key: bool = Field(True, description="false for local servers that take no key")
        timeout_s: float = Field(15.0, gt=0, le=600, allow_inf_nan=False, description="per attempt, connect to last byte")
        retries: int = Field(2, ge=0, le=10, description="further attempts after a timeout, HTTP 429/5xx or a malformed reply")
        backoff_s: float = Field(0.5, ge=0, le=60, allow_inf_nan=False, description="sleep before the first retry; doubles")
        backoff_max_s: float = Field(8.0, ge=0, le=300, allow_inf_nan=False)
        output: Literal["json_schema", "json_object", "none"] = Field("json_schema", description="how JSON output is requested")
        strict: bool = Field(True, description="json_schema strict mode")
        temperature: float | None = Field(0.2, ge=0, le=2, allow_inf_nan=False)
        max_tokens: int | None = Field(400, ge=16, le=8192)
        seed: int | None = None
        tolerance: float = Field(0.02, ge=0, le=0.2, allow_inf_nan=False,
                                 description="accepted |sum of probabilities - 1| (renormalised); more is a malformed reply")
        repair: bool = Field(True, description="on a malformed reply, tell the model what was wrong when asking again")
        probe: bool = Field(True, description="check the endpoint (GET /models) when the stage starts")
        probe_timeout_s: float = Field(3.0, gt=0, le=60, allow_inf_nan=False)
        reprobe_s: float = Field(30.0, gt=0, le=3600, allow_inf_nan=False,
                                 description="while the endpoint is down, check again this often (rules answer meanwhile)")

        @field_validator("base_url")
        @classmethod
        def _url(cls, v: str | None) -> str | None:
            if v is not None:
                _check_url(v)
            return v

    def __init__(self, params: BackendParams, env: BackendEnv):
        super().__init__(params, env)
        self.base_url = ""
        self.model = ""
        self.api_key: str | None = None
        self.stats = {
            "requests": 0, "attempts": 0, "retries": 0, "timeouts": 0, "http_errors": 0,
            "unreachable": 0, "malformed": 0, "renormalised": 0, "prompt_tokens": 0,
            "completion_tokens": 0, "last_latency_s": None, "last_delays": [],
        }

    # ------------------------------------------------------------ settings

    def prepare(self) -> None:
        p = self.params
        file_env: dict[str, str] = {}
        if p.env_file:
            path = self.env.resolve(p.env_file)
            try:
                file_env = read_env_file(path)
            except OSError as exc:
                raise BackendError(f"cannot read env_file {path}: {exc}", "config") from None

        def lookup(var: str) -> str | None:
            return os.environ.get(var) or file_env.get(var) or None

        self.base_url = (p.base_url or lookup(p.base_url_env) or "https://api.openai.com/v1").rstrip("/")
        try:
            _check_url(self.base_url)
        except ValueError as exc:
            raise BackendError(f"${p.base_url_env}: {exc}", "config") from None
        self.model = p.model or lookup(p.model_env) or "gpt-4o-mini"
        key = lookup(p.api_key_env)
        if key is None and p.api_key_file:
            path = self.env.resolve(p.api_key_file)
            try:
                key = next((ln.strip() for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()), None)
            except OSError as exc:
                raise BackendError(f"cannot read api_key_file {path}: {exc}", "no_api_key") from None
        self.api_key = key
        if key is None and p.require_api_key:
            where = f"${p.api_key_env}" + (f" or {p.api_key_file}" if p.api_key_file else "")
            raise BackendError(f"no API key ({where} is not set; set require_api_key: false for a local server)", "no_api_key")

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "base_url": self.base_url, "model": self.model}

    def _headers(self) -> dict[str, str]:
        h = {"Content-Type": "application/json"}
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        return h

    # ------------------------------------------------------------ async I/O

    async def start(self) -> None:
        """Is the endpoint there? Any HTTP answer counts, except one refusing our key."""
        if not self.params.probe:
            return
        try:
            resp = await agent_http.request("GET", f"{self.base_url}/models", headers=self._headers(),
                                            timeout=self.params.probe_timeout_s)
        except agent_http.TransportError as exc:
            raise BackendError(f"endpoint {self.base_url} unreachable: {exc}", "unreachable") from None
        if resp.status in (401, 403):
            raise BackendError(f"endpoint {self.base_url} refused the API key (HTTP {resp.status})", "api_key_refused")

    async def answer(self, request: Request) -> AgentReply:
        p = self.params
        self.stats["requests"] += 1
        messages = build_messages(request.context, request.cue)
        delays = backoff_delays(p.retries, p.backoff_s, p.backoff_max_s)
        self.stats["last_delays"] = slept = []
        last = BackendError("no attempt made", "error")
        for attempt in range(p.retries + 1):
            if attempt:
                delay = max(delays[attempt - 1], last.retry_after)
                slept.append(delay)
                self.stats["retries"] += 1
                await asyncio.sleep(delay)
            self.stats["attempts"] += 1
            body = chat_request(self.model, messages, p.output, p.temperature, p.max_tokens, p.strict, p.seed)
            t0 = time.perf_counter()
            try:
                resp = await agent_http.request(
                    "POST", f"{self.base_url}/chat/completions", json.dumps(body).encode(), self._headers(), p.timeout_s
                )
            except agent_http.TransportError as exc:
                key = "timeouts" if exc.reason == "timeout" else "unreachable"
                self.stats[key] += 1
                last = BackendError(str(exc), exc.reason, attempt + 1)
                if exc.reason == "unreachable":
                    break  # nobody listens: retrying now only delays the fallback; the stage re-probes later
                continue
            self.stats["last_latency_s"] = time.perf_counter() - t0
            if resp.status != 200:
                self.stats["http_errors"] += 1
                last = BackendError(f"HTTP {resp.status}: {resp.body[:200].decode('utf-8', 'replace')}",
                                    f"http_{resp.status}", attempt + 1)
                if resp.status == 429 or resp.status >= 500:
                    last.retry_after = _retry_after(resp.headers.get("retry-after"), p.backoff_max_s)
                    continue
                if resp.status in (401, 403):
                    last.reason = "api_key_refused"
                raise last  # 400/401/404...: asking again gives the same answer
            content: str | None = None
            try:
                content, usage = completion_content(resp.body)
                reply = parse_reply_text(content, p.tolerance)
            except ReplyError as exc:
                self.stats["malformed"] += 1
                last = BackendError(f"malformed reply: {exc}", "malformed", attempt + 1)
                if p.repair and attempt < p.retries:
                    # Show the model its own answer and what was wrong with it: a
                    # bare resend at low temperature tends to repeat the mistake.
                    turn = [{"role": "assistant", "content": content}] if content else []
                    messages = [*build_messages(request.context, request.cue), *turn, repair_message(str(exc))]
                continue
            self.stats["prompt_tokens"] += int(usage.get("prompt_tokens") or 0)
            self.stats["completion_tokens"] += int(usage.get("completion_tokens") or 0)
            if reply.drift:
                self.stats["renormalised"] += 1
            return reply
        raise last


def _check_url(url: str) -> None:
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"{url!r} is not an http(s) URL")


def _retry_after(value: str | None, cap: float) -> float:
    try:
        return min(cap, max(0.0, float(value))) if value else 0.0
    except ValueError:
        return 0.0  # an HTTP date: rare from these servers; use our own backoff
