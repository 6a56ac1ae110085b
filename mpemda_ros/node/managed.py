"""
The managed (lifecycle) node: the planner's interface in the states of a ROS 2 managed node.

The executable ``managed_planner`` runs :class:`ManagedPlannerNode`, an
``rclpy.lifecycle.LifecycleNode`` with the interface of ``planner`` (the same
:class:`~mpemda_ros.node.shell.PlannerShell`), driven through ``~/change_state`` and
``~/get_state`` as nav2_lifecycle_manager drives its servers:

* unconfigured: the parameters only (they can be set);
* configure: validates the parameters, loads the scene, creates the topics, services and
  timers (publishers are lifecycle publishers); a bad parameter or scene fails the
  transition with the reason logged;
* inactive: the subscriptions keep the newest inputs, nothing is published and nothing is
  planned (``~/plan`` answers an empty path);
* activate: enables the publishers and starts the worker, which plans the newest inputs;
* deactivate: stops the worker (cancels a running plan) and disables the publishers;
* cleanup / shutdown: destroys the interface.
"""

from typing import Callable, List, Optional

from lifecycle_msgs.srv import ChangeState
from mpemda_ros.node import shell
from mpemda_ros.node.parameters import NODE_NAME
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import QoSProfile


class ManagedPlannerNode(shell.PlannerShell, LifecycleNode):
    """The planner as a managed node (see the module docstring for its states)."""

    def __init__(self, **kwargs) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self.declare_planner()
        self._active = False
        # rclpy 7.1's ~/change_state callback raises RCLError ("Transition is not
        # registered") for a transition that the current state does not have, e.g.
        # `ros2 lifecycle set` activate while unconfigured; raised in the executor it ends
        # the process. Refused instead (success false), as rclcpp's lifecycle node does.
        service = self._service_change_state
        service.callback = self._refusing_unavailable(service.callback)

    def _refusing_unavailable(self, callback: Callable) -> Callable:
        """Wrap the ~/change_state callback: an unavailable transition answers false."""
        def change_state(request: ChangeState.Request, response: ChangeState.Response
                         ) -> ChangeState.Response:
            try:
                return callback(request, response)
            except Exception as error:  # noqa: B902  rclpy raises RCLError (private type)
                self.get_logger().warning('transition %d (%r) refused: %s' % (
                    request.transition.id, request.transition.label, error))
                response.success = False
                return response
        return change_state

    def make_publisher(self, msg_type: type, topic: str, qos: QoSProfile) -> object:
        """Return a lifecycle publisher: it publishes only while the node is active."""
        return self.create_lifecycle_publisher(msg_type, topic, qos,
                                               qos_overriding_options=shell.QOS_OVERRIDES)

    def drop_publisher(self, publisher: object) -> None:
        """Destroy a lifecycle publisher."""
        self.destroy_lifecycle_publisher(publisher)

    def planning_enabled(self) -> bool:
        """Return whether the node plans: only while active."""
        return self._active and self.store is not None

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Create the interface from the current parameters (inactive afterwards)."""
        try:
            self.create_interface(self.current_settings())
        except (ValueError, OSError) as error:
            self.get_logger().error('cannot configure: %s' % error)
            self.destroy_interface()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Enable the publishers, then plan the newest inputs."""
        result = super().on_activate(state)
        self._active = True
        self.start_worker('activate')
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop planning (a running plan is cancelled), then disable the publishers."""
        self._active = False
        self.stop(shell.WORKER_JOIN_TIMEOUT)
        self.worker = None
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy the interface (unconfigured afterwards)."""
        self.destroy_interface()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop and destroy everything, from whichever state."""
        self._active = False
        self.destroy_interface()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy the interface and go back to unconfigured."""
        self._active = False
        self.destroy_interface()
        return TransitionCallbackReturn.SUCCESS


def main(args: Optional[List[str]] = None, exit_process: bool = True) -> int:
    """Run the managed node (executable ``managed_planner``), as :func:`shell.main`."""
    return shell.main(args, exit_process, node_class=ManagedPlannerNode,
                      program='managed_planner')
