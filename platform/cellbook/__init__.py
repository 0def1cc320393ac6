"""cellbook: the robot cell service, a package beside the platform core (``ablations``).

One host holds the hardware in a Ray actor (``cell``: the actor's body, its rules and errors;
``remotecell``: starting and stopping it, and ``RemoteCell``, the cell protocol over it); users book
slots of its time in a slot book (``slots``, ``slotstore``, ``slotwindows``, ``slotruns``, ``slotbook``)
over an HTTP API (``cellapi``, ``cellrequests``, ``cellhttp``, ``cellpage``, the calendar and API pages in
``static/``) or the ``ablations cell`` commands (``cli_cell``, a ``CellClient`` of ``cellclient``);
``cellservice`` ties them together, and ``celljob`` runs a booked job's step on the cell when its slot
begins. ``cellconfig`` reads the service's configuration file.

It depends one way on the core: it imports ``ablations`` (the study spec, the model registry, the trial
runner ``context``/``trialtask``/``upstream``, tracking, runtime and CLI helpers), and ``ablations`` never
imports it; its ``cell`` command group plugs into the ``ablations`` CLI through the ``ablations.commands``
entry point (pyproject.toml). The cell object is made by the factory the configuration names
(``cell_factory``), and a job's step by its study file, so nothing here imports the science.
"""
