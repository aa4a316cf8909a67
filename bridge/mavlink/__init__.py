"""MAVLink 2: the hot-path codec (:mod:`.codec`), messages pymavlink's common dialect lacks
(:mod:`.extra`), signing (:mod:`.signing`), the vehicle side of a plant (:mod:`.vehicle`) and
the controller side of an offboard link (:mod:`.offboard`)."""
