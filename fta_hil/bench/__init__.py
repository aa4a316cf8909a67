"""Every benchmark of `fta-hil bench`, one module each: the simulator (:mod:`.sim`), Theorem 1
over random trials (:mod:`.theorem`), discretisations (:mod:`.discrete`), launched fleets
(:mod:`.fleet`), faults (:mod:`.faults`), the firmware step (:mod:`.firmware`), a long soak
(:mod:`.soak`), latency across processes (:mod:`.split`), the MAVLink codec (:mod:`.codec`) and
the mesh backends (:mod:`.mesh`)."""
