"""The real robot: driver interfaces (``drivers``) and their hardware implementations (``hardware``,
optional extra ``[real]``), tactile calibration (``tactile``), the observation on hardware
(``observation``), the safety filter and watchdog (``safety``), the 20 Hz deployment loop (``loop``) and
its HDF5 trial log (``trial_log``), the hardware trial protocol with Table 1 (``protocol``), rig files
(``rig``), ManiSkill's ``BaseRealAgent`` view of the rig (``agent``) and the digital twin (``twin``)
that runs all of it in tests. Modules are imported where they are used: nothing here needs hardware."""
