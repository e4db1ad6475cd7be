"""A node's private parameters as it reads them, and those set that it never reads: a typo such as
``_rolling_windw:=5`` is otherwise silently ignored."""


class AskedParams:
    """rospy.get_param / has_param that remember each name asked for; ``unread()`` names the node's private
    parameters set on the server that were not (a dictionary parameter counts as read with its name)."""

    def __init__(self, rospy):
        self._rospy = rospy
        self.asked = set()

    def get(self, name, default=None):
        self.asked.add(self._rospy.resolve_name(name))
        return self._rospy.get_param(name, default)

    def has(self, name):
        self.asked.add(self._rospy.resolve_name(name))
        return self._rospy.has_param(name)

    def unread(self):
        """The private parameters (as ~name, sorted) set for this node and never asked for."""
        prefix = self._rospy.get_name().rstrip("/") + "/"
        unread = set()
        for name in self._rospy.get_param_names():
            if not name.startswith(prefix):
                continue
            if name in self.asked or any(name.startswith(asked + "/") for asked in self.asked):
                continue
            unread.add("~" + name[len(prefix):].split("/")[0])
        return sorted(unread)

    def warn_unread(self, node):
        unread = self.unread()
        if unread:
            self._rospy.logwarn("%s: private parameter%s %s set but not one of this node's: ignored (a typo?)"
                                % (node, "s" if len(unread) > 1 else "", ", ".join(unread)))
        return unread
