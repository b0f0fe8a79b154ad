"""``quadlocd doctor``: is this flight controller set up for quadlocd? (docs/daemon.md, "The doctor").

- :mod:`~quadlocd.doctor.param_client`: reads and sets parameters over an :class:`AutopilotLink`;
- :mod:`~quadlocd.doctor.session`: one observation of the link (parameters, stream rates, origin, TIMESYNC,
  EKF status) into an :class:`~quadlocd.doctor.observation.Observation`, and ``--fix``;
- :mod:`~quadlocd.doctor.rules` and :mod:`~quadlocd.doctor.checks`: pure functions from an observation
  and the config to results (status, found, expected, fix);
- :mod:`~quadlocd.doctor.live`: the same checks inside the daemon ("Checks while running");
- :mod:`~quadlocd.doctor.report`: text lines and JSON; :mod:`~quadlocd.doctor.command`: the command.
"""
