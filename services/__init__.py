"""bonedrill's numerical core: the paper (Jin et al.) as pure numpy/scipy code.

Read top to bottom the modules follow the pipeline: scan -> phantom -> path -> force ->
identify -> recognizer -> registration -> wrench_sim. Nothing here imports the web layer,
reads the environment or the clock.
"""
