//! Every kind of malformed or unsupported URDF is refused with its own error, naming the
//! description and the element at fault.

use robot_model::{Model, ModelError, Shape};

const INERTIAL: &str = r#"<inertial><mass value="1"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>"#;

fn link(name: &str) -> String {
    format!(r#"<link name="{name}">{INERTIAL}</link>"#)
}

fn joint(name: &str, kind: &str, parent: &str, child: &str) -> String {
    format!(
        r#"<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>"#
    )
}

fn robot(body: &str) -> String {
    format!(r#"<robot name="t">{body}</robot>"#)
}

fn parse(body: &str) -> Result<Model, ModelError> {
    Model::from_urdf_str(&robot(body), "test.urdf")
}

fn two_link(extra_link: &str) -> String {
    format!(
        "{}{}{}",
        link("a"),
        extra_link,
        joint("j", "revolute", "a", "b")
    )
}

#[test]
fn a_valid_two_link_robot_parses() {
    let m = parse(&two_link(&link("b"))).unwrap();
    assert_eq!(m.nv(), 1);
}

#[test]
fn joint_naming_a_missing_parent_link() {
    let err = parse(&format!(
        "{}{}",
        link("b"),
        joint("j", "revolute", "nowhere", "b")
    ))
    .unwrap_err();
    assert!(
        matches!(&err, ModelError::MissingLink { role: "parent", link, .. } if link == "nowhere"),
        "{err}"
    );
    assert!(err.to_string().contains("test.urdf"), "{err}");
}

#[test]
fn a_loop_through_two_parents() {
    let body = format!(
        "{}{}{}{}{}",
        link("a"),
        link("b"),
        link("c"),
        joint("j1", "revolute", "a", "b"),
        joint("j2", "revolute", "a", "c"),
    ) + &joint("j3", "revolute", "c", "b");
    let err = parse(&body).unwrap_err();
    assert!(
        matches!(err, ModelError::TwoParents { ref link, .. } if link == "b"),
        "{err}"
    );
}

#[test]
fn a_cycle_detached_from_the_root() {
    let body = format!(
        "{}{}{}{}{}{}",
        link("a"),
        link("b"),
        link("c"),
        joint("j1", "revolute", "a", "b"),
        joint("j2", "revolute", "c", "c2"),
        link("c2"),
    ) + &joint("j3", "revolute", "c2", "c");
    let err = parse(&body).unwrap_err();
    assert!(
        matches!(err, ModelError::Loop { ref links, .. } if links.len() == 2),
        "{err}"
    );
}

#[test]
fn unsupported_and_unknown_joint_types() {
    let err = parse(&format!(
        "{}{}{}",
        link("a"),
        link("b"),
        joint("j", "prismatic", "a", "b")
    ))
    .unwrap_err();
    assert!(
        matches!(err, ModelError::UnsupportedJointType { ref kind, .. } if kind == "prismatic"),
        "{err}"
    );
    let err = parse(&format!(
        "{}{}{}",
        link("a"),
        link("b"),
        joint("j", "hinge", "a", "b")
    ))
    .unwrap_err();
    assert!(matches!(err, ModelError::Parse { .. }), "{err}");
    assert!(err.to_string().contains("hinge"), "{err}");
}

#[test]
fn negative_and_zero_mass() {
    let neg = r#"<link name="b"><inertial><mass value="-1"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>"#;
    let err = parse(&two_link(neg)).unwrap_err();
    assert!(
        matches!(err, ModelError::NonPositiveMass { ref link, .. } if link == "b"),
        "{err}"
    );
    let zero = r#"<link name="b"><inertial><mass value="0"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>"#;
    let err = parse(&two_link(zero)).unwrap_err();
    assert!(matches!(err, ModelError::NonPositiveMass { .. }), "{err}");
    // A moving link with no inertial at all has nothing to move.
    let err = parse(&two_link(r#"<link name="b"/>"#)).unwrap_err();
    assert!(
        matches!(err, ModelError::MasslessBody { ref link, .. } if link == "b"),
        "{err}"
    );
}

#[test]
fn inertia_not_positive_definite_or_unphysical() {
    for (ixx, iyy, izz) in [("0.1", "-0.1", "0.1"), ("0.1", "0.1", "0.5")] {
        let bad = format!(
            r#"<link name="b"><inertial><mass value="1"/><inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial></link>"#
        );
        let err = parse(&two_link(&bad)).unwrap_err();
        assert!(
            matches!(err, ModelError::InvalidInertia { ref link, .. } if link == "b"),
            "{err}"
        );
    }
}

#[test]
fn non_finite_values_and_inverted_limits() {
    let body = two_link(&link("b")).replace(r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 NaN"/>"#);
    let err = parse(&body).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::InvalidValue {
                field: "axis xyz",
                ..
            }
        ),
        "{err}"
    );
    let body = two_link(&link("b")).replace(r#"lower="-1" upper="1""#, r#"lower="1" upper="-1""#);
    let err = parse(&body).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::InvalidValue {
                field: "limit lower/upper",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn collision_shapes_are_kept_on_their_links_frames_and_bad_sizes_refused() {
    let collision = |geometry: &str| {
        format!(
            r#"<link name="b">{INERTIAL}<collision><origin xyz="0 0 0.1" rpy="0 0 0"/><geometry>{geometry}</geometry></collision><collision><geometry><mesh filename="b.stl"/></geometry></collision></link>"#
        )
    };
    let m = parse(&two_link(&collision(
        r#"<cylinder radius="0.05" length="0.2"/>"#,
    )))
    .unwrap();
    // The mesh is not kept; the cylinder is, on link b's frame, 0.1 m along its z.
    assert_eq!(m.collisions.len(), 1, "{:?}", m.collisions);
    let c = m.collisions[0];
    assert_eq!(m.frame(c.frame).name, "b");
    assert_eq!(
        c.placement.translation,
        nalgebra::Vector3::new(0.0, 0.0, 0.1)
    );
    assert_eq!(
        c.shape,
        Shape::Cylinder {
            radius: 0.05,
            length: 0.2
        }
    );
    for bad in [
        r#"<cylinder radius="-0.05" length="0.2"/>"#,
        r#"<sphere radius="NaN"/>"#,
    ] {
        let err = parse(&two_link(&collision(bad))).unwrap_err();
        assert!(
            matches!(err, ModelError::InvalidValue { field: "geometry", ref element, .. } if element == "link 'b' collision 1"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn structural_errors() {
    let err = parse("").unwrap_err();
    assert!(matches!(err, ModelError::NoLinks { .. }), "{err}");
    let err = parse(&format!("{}{}", link("a"), link("a"))).unwrap_err();
    assert!(matches!(err, ModelError::DuplicateLink { .. }), "{err}");
    let err = parse(&format!("{}{}", link("a"), link("b"))).unwrap_err();
    assert!(matches!(err, ModelError::MultipleRoots { .. }), "{err}");
    let err = parse(&format!(
        "{}{}{}",
        link("a"),
        link("b"),
        joint("j", "fixed", "a", "b")
    ))
    .unwrap_err();
    assert!(matches!(err, ModelError::NoJoints { .. }), "{err}");
    let err = Model::from_urdf_file("/nonexistent/robot.urdf").unwrap_err();
    assert!(
        matches!(err, ModelError::Read { .. })
            && err.to_string().contains("/nonexistent/robot.urdf"),
        "{err}"
    );
    let err = parse("<link name=").unwrap_err();
    assert!(matches!(err, ModelError::Parse { .. }), "{err}");
}
