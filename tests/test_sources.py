"""Observations from several topics: the source strings, field selection and the synchroniser
(dmgdp_ros/sources.py, on real ROS message classes, no DDS)."""

import numpy as np
import pytest

pytest.importorskip("rclpy")
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from dmgdp_ros.sources import ObservationAssembler, StaleSource, parse_source  # noqa: E402
from dmgdp_ros.observations import MalformedObservation  # noqa: E402


@pytest.mark.parametrize("spec, message", [
    ("/odom nav_msgs/Odometry", "need 'TOPIC TYPE FIELD"),
    ("/odom geometry_msgs/Pose position.x", "type must be one of"),
    ("/odom nav_msgs/Odometry pose..x", "cannot read field"),
    ("/odom nav_msgs/Odometry pose.covariance[a,b]", "integers only"),
])
def test_a_bad_source_string_names_what_is_wrong(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_source(spec)


def _joints(stamp_s=None, **fields):
    msg = JointState(name=["a", "b"], **fields)
    if stamp_s is not None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp_s), int(round(stamp_s % 1 * 1e9))
    return msg


def test_fields_by_joint_name_by_index_and_by_path():
    source = parse_source("/j sensor_msgs/JointState position[b,a] effort")
    np.testing.assert_array_equal(source.read(_joints(position=[1.0, 2.0], effort=[3.0, 4.0])), [2.0, 1.0, 3.0, 4.0])
    with pytest.raises(MalformedObservation, match="lacks joints"):
        parse_source("/j sensor_msgs/JointState position[c]").read(_joints(position=[1.0, 2.0]))
    odom = Odometry()
    odom.pose.covariance[4] = 7.0
    odom.twist.twist.linear.x = 1.5
    source = parse_source("/o nav_msgs/Odometry pose.covariance[4,0] twist.twist.linear.x")
    np.testing.assert_array_equal(source.read(odom), [7.0, 0.0, 1.5])


def test_the_trigger_assembles_only_with_young_sources_within_the_slop():
    assembler = ObservationAssembler([parse_source("/j sensor_msgs/JointState position[a]"),
                                      parse_source("/k sensor_msgs/JointState velocity[b]")], max_age_s=0.1, slop_s=0.02)
    assembler.update(0, _joints(10.0, position=[1.0, 2.0]), now_s=5.0)
    with pytest.raises(StaleSource, match="no message yet on /k"):
        assembler.assemble(5.0)
    assembler.update(1, _joints(10.01, velocity=[3.0, 4.0]), now_s=5.0)
    np.testing.assert_array_equal(assembler.assemble(5.05), [1.0, 4.0])
    with pytest.raises(StaleSource, match="old"):
        assembler.assemble(5.2)
    assembler.update(1, _joints(10.5, velocity=[3.0, 4.0]), now_s=5.2)
    assembler.update(0, _joints(10.2, position=[1.0, 2.0]), now_s=5.2)  # both young, stamps 0.3 s apart
    with pytest.raises(StaleSource, match="sync_slop_s"):
        assembler.assemble(5.2)
    with pytest.raises(ValueError, match="more than once"):
        ObservationAssembler([parse_source("/j sensor_msgs/JointState position[a]")] * 2, 0.1, 0.02)


def test_the_node_subscribes_to_every_declared_source_type():
    from dmgdp_ros.robot import SOURCE_MESSAGES
    from dmgdp_ros.sources import SOURCE_TYPES

    assert set(SOURCE_MESSAGES) == set(SOURCE_TYPES)
    for name, message in SOURCE_MESSAGES.items():
        assert name.endswith("/" + message.__name__)
