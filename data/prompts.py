"""Agent words in a prompt, and the prompt without them.

A prompt reaches the generator twice: through z_task (the task encoder reads it) and through the frozen
backbone's own text cross-attention, which a transfer keeps unchanged. A prompt that names the agent ("a human
hand lifts the red box") may then draw the source's agent whatever z_emb says; `neutral_prompt` replaces
each agent phrase by one neutral phrase, so that only z_emb names the embodiment (docs/evaluation.md, "Agent
words in the prompt"; measured in results/conditioning-strength-cpu2-2026-12-16-a095093.md).
"""

from __future__ import annotations

import re

NEUTRAL_AGENT = "the agent"
AGENT_WORDS = ("keep", "neutral")  # the transfer's settings: the prompt as it is, or neutral_prompt of it
_COLOURS = r"(?:grey|gray|black|white|red|blue|green|yellow|silver|metal|metallic)"
_KINDS = (r"(?:(?:human|left|right|person's|someone's|his|her|their|my|a person's)\s+)?(?:hands?|fingers?|fist|palm)"
          r"|(?:(?:parallel|two-finger|robot(?:ic)?|franka|panda|ur5|xarm|g1|h1)[\s-]+)*"
          r"(?:grippers?|end[\s-]effectors?|arms?|robots?|claws?|jaws?|manipulators?)")
AGENT_PHRASE = re.compile(rf"\b(?:(?:a|an|the|one)\s+)?(?:{_COLOURS}\s+)*(?:{_KINDS})\b", re.IGNORECASE)


def agent_words(prompt: str) -> list[str]:
    """The agent phrases of a prompt, as written."""
    return [m.group(0) for m in AGENT_PHRASE.finditer(prompt)]


def neutral_prompt(prompt: str, neutral: str = NEUTRAL_AGENT) -> str:
    """`prompt` with every agent phrase replaced by `neutral` ("a human hand lifts the box" -> "the agent lifts
    the box"); a prompt without one is returned unchanged."""
    return re.sub(r"\s+", " ", AGENT_PHRASE.sub(neutral, prompt)).strip()
