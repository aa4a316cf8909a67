"""A virtual fleet: what it is (:mod:`.spec`), one agent and its per-tick chain (:mod:`.agent`,
:mod:`.plant`), the workers that tick agents in lockstep or real time (:mod:`.workers`), the
worker process (:mod:`.process`), the launcher (:mod:`.launch`), the fault plan
(:mod:`.fault_plan`) and the in-process reference it is checked against (:mod:`.reference`)."""
