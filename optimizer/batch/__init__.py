"""``diffhead batch``: many avatars, one bundle each, resumable, on one machine or a Ray cluster.

- :mod:`.rows`: the prompts file (text, JSON or CSV) as rows of prompt, seed and overrides;
- :mod:`.manifest`: ``DIR/manifest.json``, the state of every row, written atomically;
- :mod:`.avatar`: one avatar as a ``diffhead generate`` child process (resumed from its
  checkpoint when one is there), the unit both engines run;
- :mod:`.engines`: ``local`` (one avatar after another, no Ray needed) and ``ray`` (one Ray task
  per avatar with ``num_gpus`` each), with the same retries and the same manifest.
"""
