"""Reports: the MLflow runs and artifacts of a sweep -> tables, figures and one HTML page (``ablations report``).

Reads runs only, through the platform core (``ablations.readback``) and the shared statistics (``rates``);
never imports ``grasping``, runs no model. ``collect`` reads the sweep and the stages' roles,
``aggregate`` pools the numbers, ``figures``, ``paired``, ``agreement`` and ``affordance`` draw them,
``html`` writes the page, ``report`` builds it, ``browser`` checks it in headless Chromium, ``cli`` is the
``report`` command group.
"""
