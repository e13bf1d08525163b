"""The affective agent's kernels: topology, action vocabulary, context, prompt, reply, Bayes fusion, call policy.

Everything here is plain Python/numpy without asyncio; the stage
(``bioai2d_plugins.agent``) and the backends (``bioai2d_plugins.agent_backends``)
are the async adapters. See ``docs/agent.md``.
"""
