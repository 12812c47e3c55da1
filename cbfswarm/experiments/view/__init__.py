"""The browser view of a swarm: live (``cbfswarm view --swarm S``) or a recording
(``cbfswarm view run.mcap``); see ``docs/record.md``. Needs the ``view`` extra."""
