"""caril-eval as stages (``pipeline.STAGES``): load runs -> offline -> arm contexts -> closed loop -> analysis
-> results.json -> reporting; ``cli`` parses, ``plan`` checks the arguments into one typed plan."""
