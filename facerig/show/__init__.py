"""The show folder (``facerig serve --show DIR``): presets, clips, cues and takes (SPEC §1, §5; issue 11).

``showfile`` reads and writes show.toml, ``playback`` plays clips and joins them in latent space,
``takes`` records what was rendered, and ``show`` ties them together behind the controllers'
:class:`facerig.control.source.ShowTarget` and the server's per-frame hook.
"""
