"""The scene context the agent reasons in: scenario, owner, robot dog, relationship, free text.

Supp. Note 8 gives ChatGPT "contextual information (scenario, user/dog
profiles, relationship)" next to the tactile cue. Here that is a validated
model, given inline as the agent stage's ``context`` param or loaded from a
YAML file (``context_file``, relative to the config); an inline context
overrides the file's fields one top-level key at a time, so a scene can reuse
a profile file and change only the scenario (``--set agent.context.scenario=…``).

Unknown keys are errors (a misspelt ``relationshp`` would otherwise silently
drop the relationship from every prompt), reported as ``FILE:LINE: message``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError, Problem


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Profile(_Strict):
    """A person or a robot: a name, character traits and free description."""

    name: str = Field("", max_length=80)
    traits: tuple[str, ...] = Field((), max_length=32, description="short adjectives: cheerful, playful, shy, …")
    description: str = Field("", max_length=1000)

    def is_empty(self) -> bool:
        return not (self.name or self.traits or self.description)

    def text(self) -> str:
        return " ".join([self.name, *self.traits, self.description]).strip()


class SceneContext(_Strict):
    """Everything the agent knows about the scene besides the touch."""

    scenario: str = Field("", max_length=1000, description="what is happening: 'the owner comes home from work in the evening'")
    owner: Profile = Field(default_factory=Profile, description="the person touching the pad")
    robot: Profile = Field(default_factory=Profile, description="the robot dog's own character")
    relationship: str = Field("", max_length=1000, description="how owner and dog relate: 'best friends for six years'")
    notes: str = Field("", max_length=2000, description="anything else the agent should know")

    def is_empty(self) -> bool:
        return not (self.scenario or self.relationship or self.notes) and self.owner.is_empty() and self.robot.is_empty()

    def digest(self) -> str:
        """A short stable hash: the cache key's context part (a changed context misses the cache)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def owner_text(self) -> str:
        """Everything that describes the owner's likely state (for the rules' lexicon)."""
        return " ".join([self.scenario, self.owner.text(), self.relationship, self.notes])

    def merged(self, override: "SceneContext", fields: set[str]) -> "SceneContext":
        """This context with ``fields`` taken from ``override`` (the inline param over the file)."""
        return self.model_copy(update={k: getattr(override, k) for k in fields})


def load_context_file(path: Path) -> SceneContext:
    """Read and validate a context YAML file; ConfigError with FILE:LINE per problem."""
    # The config loader's YAML reader keeps each value's line; reuse it so a
    # context file reports its mistakes exactly like a scene config does.
    from ..config import pyd_problems, read_yaml_file

    file = str(path)
    data, lines = read_yaml_file(path, "context")
    if not isinstance(data, dict):
        raise ConfigError(Problem(file, 1, "a context file must be a mapping (scenario, owner, robot, relationship, notes)"))
    try:
        return SceneContext.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(pyd_problems(exc, (), file, lines, {})) from None
