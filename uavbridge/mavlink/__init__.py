"""The bridge's MAVLink side: protocol constants (:mod:`.protocol`) and the asyncio
link to one vehicle (:mod:`.link`)."""
