"""The agent registry as auxrl reads it: workers/agent_registry.py with auxrl's own agents in it.

TD3 and SAC register the way a plugin's agents do, at the foot of their own modules (workers/td3.py, sac.py),
which this module imports; every part of auxrl that looks an agent up imports it from here, so that the built-in
agents are there however auxrl was entered (a command, a Ray worker, a test).
"""

from __future__ import annotations

from workers import sac, td3  # noqa: F401  (their rank orders them, TD3 first, whichever is imported first)
from workers.agent_registry import (
    AGENTS,
    Agent,
    AgentBlocks,
    AgentKind,
    AgentStyle,
    agent_style,
    check_algo,
    register_agent,
    styles_said,
)

__all__ = ["AGENTS", "Agent", "AgentBlocks", "AgentKind", "AgentStyle", "agent_style", "check_algo", "register_agent",
           "styles_said"]
