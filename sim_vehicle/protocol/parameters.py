"""The parameter protocol: PARAM_REQUEST_LIST / _READ, PARAM_SET and the PARAM_VALUE
answers, in each flavour's encoding."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_PX4

from ..autopilot import ACCEPTED, Outcome, Result, Severity
from ..params import ALIASES, MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParamError
from .base import ProtocolBase, float_bytes_to_int, int_to_float_bytes, text_of


class ParametersMixin(ProtocolBase):
    """Parameter messages."""

    def _param_value(self, i: int, name: str, listed: bool = False
                     ) -> mavlink.MAVLink_param_value_message:
        """PARAM_VALUE under `name`. Its index: ArduPilot gives a parameter's list index
        only when the list or an index was asked for (`listed`) and 65535 otherwise (a
        read by name echoes the -1 it was asked with; a set's confirmation, as every
        unsolicited PARAM_VALUE recorded, carries -1); PX4 always the list index. An alias
        (an old name) is answered under that name with 65535: it is not on the list."""
        p = self.params
        name = name.upper()
        on_list = listed or self.flavour == FLAVOUR_PX4
        index = p.index_of(name) if on_list and name not in ALIASES else 65535
        spec, value = p.spec(name), p.value(name, i)
        mav_type = spec.mav_type
        if self.flavour == FLAVOUR_PX4 and spec.integer:
            # PX4: every integer is an INT32 whose bytes fill the float field.
            mav_type, value = MAV_PARAM_TYPE_INT32, int_to_float_bytes(int(value))
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), value, mav_type, p.count, index)

    def _param_request_list(self, i: int, link: object, msg: mavlink.MAVLink_message,
                            wall_s: float) -> None:
        for name in self.params.names:
            self._reply(i, link, self._param_value(i, name, listed=True))

    def _param_request_read(self, i: int, link: object, msg: mavlink.MAVLink_message,
                            wall_s: float) -> None:
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
            what = f"index {msg.param_index}"
        else:
            name = text_of(msg.param_id)
            what = repr(name)
            name = name if self.params.index_of(name) is not None else None
        if name is None:
            text = f"PARAM_REQUEST_READ: no parameter {what}"
            self.sink.note(i, "warning", text)
            self.statustext(i, Severity.WARNING, text, link)
            return
        self._reply(i, link, self._param_value(i, name, listed=msg.param_index >= 0))

    def _param_set(self, i: int, link: object, msg: mavlink.MAVLink_message,
                   wall_s: float) -> None:
        name, value = text_of(msg.param_id), msg.param_value
        if self.flavour == FLAVOUR_PX4 and self.params.offers(name):
            spec = self.params.spec(name)
            wanted = MAV_PARAM_TYPE_INT32 if spec.integer else MAV_PARAM_TYPE_REAL32
            if msg.param_type != wanted:
                # As PX4: a PARAM_SET whose type is not the parameter's is ignored, no reply.
                self.sink.note(i, "warning", f"PARAM_SET {spec.name}: type {msg.param_type} "
                               f"is not the parameter's {wanted}, ignored (as PX4)")
                self.sink.record(i, "param", {"name": spec.name, "value": value, "ok": False,
                                              "reason": "param type mismatch"})
                return
            if spec.integer:
                value = float(float_bytes_to_int(value))  # byte-wise, as PX4 reads it
        self._set_param(i, link, name, value, reply=True)

    def _set_param(self, i: int, link: object, name: str, value: float,
                   reply: bool) -> Outcome:
        try:
            # From the wire only this flavour's names; the simulator's own calls (reply
            # False, e.g. DO_FENCE_ENABLE) may set a column the flavour does not list.
            spec = self.params.wire_spec(name) if reply else self.params.spec(name)
            self.params.set(i, spec.name, value)
        except ParamError as exc:
            self.sink.note(i, "warning", f"PARAM_SET {exc}")
            if reply:  # else the command's ACK carries the reason
                if self.params.index_of(name) is not None:
                    # The unchanged value tells the client that the set failed ...
                    self._reply(i, link, self._param_value(i, name))
                self.statustext(i, Severity.WARNING, str(exc), link)  # ... and this why
            self.sink.record(i, "param", {"name": name, "value": value, "ok": False,
                                          "reason": str(exc)})
            return Outcome(Result.DENIED, str(exc))
        if reply:  # from the wire: stored, whatever a command had changed for this boot
            self.ap.unsaved[i].pop(spec.name, None)
        vehicles = range(self.ap.n) if spec.scope == "sim" else (i,)
        for v in vehicles if self.params.offers(spec.name) else ():
            self.sink.broadcast(v, self.framers[v].message(self._param_value(v, spec.name)))
        if reply and name.upper() in ALIASES:  # the asker waits for the name it used
            self._reply(i, link, self._param_value(i, name))
        self.sink.record(i, "param", {"name": spec.name, "value": self.params.value(
            spec.name, i), "ok": True})
        return ACCEPTED
