//! A URDF reader: links, joints, origins, axes and limits (the kinematics; visual, collision and
//! inertial elements are skipped).
//!
//! Errors name the file, the line and column, and the element at fault.

use glam::{DQuat, DVec3};

use crate::Iso;

/// A URDF joint type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointType {
    /// Rotation about the axis, within limits.
    Revolute,
    /// Rotation about the axis, no limits.
    Continuous,
    /// Translation along the axis, within limits.
    Prismatic,
    /// No motion.
    Fixed,
}

/// Joint limits from `<limit>`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limit {
    /// Lower position limit (rad or m).
    pub lower: f64,
    /// Upper position limit (rad or m).
    pub upper: f64,
    /// Velocity limit (rad/s or m/s); infinite when absent.
    pub velocity: f64,
    /// Effort limit (N m or N); infinite when absent.
    pub effort: f64,
}

/// One `<joint>`.
#[derive(Debug, Clone, PartialEq)]
pub struct UrdfJoint {
    /// `name`.
    pub name: String,
    /// `type`.
    pub kind: JointType,
    /// `<parent link>`.
    pub parent: String,
    /// `<child link>`.
    pub child: String,
    /// `<origin>`: the joint frame in the parent link's frame.
    pub origin: Iso,
    /// `<axis>` in the joint frame, unit length (x by default, as the URDF specification says).
    pub axis: DVec3,
    /// `<limit>`, when present.
    pub limit: Option<Limit>,
    /// Line of the element (1-based).
    pub line: u32,
}

/// A parsed robot description.
#[derive(Debug, Clone, PartialEq)]
pub struct Urdf {
    /// `<robot name>`.
    pub name: String,
    /// Link names in document order.
    pub links: Vec<String>,
    /// Joints in document order.
    pub joints: Vec<UrdfJoint>,
}

/// What is wrong with a URDF, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{source_name}:{line}:{column}: {message}")]
pub struct UrdfError {
    /// The file (or other source) the text came from.
    pub source_name: String,
    /// Line, 1-based.
    pub line: u32,
    /// Column, 1-based.
    pub column: u32,
    /// What is wrong.
    pub message: String,
}

struct Ctx<'a> {
    doc: &'a roxmltree::Document<'a>,
    source_name: &'a str,
}

impl Ctx<'_> {
    fn err(&self, node: roxmltree::Node<'_, '_>, message: String) -> UrdfError {
        let pos = self.doc.text_pos_at(node.range().start);
        UrdfError {
            source_name: self.source_name.to_string(),
            line: pos.row,
            column: pos.col,
            message,
        }
    }

    fn attr<'n>(&self, node: roxmltree::Node<'n, '_>, name: &str) -> Result<&'n str, UrdfError> {
        node.attribute(name).ok_or_else(|| {
            self.err(
                node,
                format!("<{}> has no `{name}` attribute", node.tag_name().name()),
            )
        })
    }

    fn floats<const N: usize>(
        &self,
        node: roxmltree::Node<'_, '_>,
        name: &str,
        default: [f64; N],
    ) -> Result<[f64; N], UrdfError> {
        let Some(text) = node.attribute(name) else {
            return Ok(default);
        };
        let mut out = [0.0; N];
        let mut parts = text.split_whitespace();
        for slot in &mut out {
            let part = parts
                .next()
                .ok_or_else(|| self.err(node, format!("`{name}=\"{text}\"` needs {N} numbers")))?;
            *slot = part
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| {
                    self.err(node, format!("`{name}`: `{part}` is not a finite number"))
                })?;
        }
        if parts.next().is_some() {
            return Err(self.err(
                node,
                format!("`{name}=\"{text}\"` has more than {N} numbers"),
            ));
        }
        Ok(out)
    }

    fn float(&self, node: roxmltree::Node<'_, '_>, name: &str) -> Result<Option<f64>, UrdfError> {
        match node.attribute(name) {
            None => Ok(None),
            Some(_) => Ok(Some(self.floats::<1>(node, name, [0.0])?[0])),
        }
    }
}

fn child<'a, 'i>(node: roxmltree::Node<'a, 'i>, tag: &str) -> Option<roxmltree::Node<'a, 'i>> {
    node.children()
        .find(|c| c.is_element() && c.tag_name().name() == tag)
}

/// Rotation from URDF roll, pitch, yaw (fixed axes x, then y, then z).
pub fn rpy_to_quat(rpy: [f64; 3]) -> DQuat {
    DQuat::from_rotation_z(rpy[2]) * DQuat::from_rotation_y(rpy[1]) * DQuat::from_rotation_x(rpy[0])
}

/// Parses URDF text; `source_name` names it in errors.
pub fn parse(text: &str, source_name: &str) -> Result<Urdf, UrdfError> {
    let doc = roxmltree::Document::parse(text).map_err(|e| {
        let pos = e.pos();
        UrdfError {
            source_name: source_name.to_string(),
            line: pos.row,
            column: pos.col,
            message: format!("not well-formed XML: {e}"),
        }
    })?;
    let cx = Ctx {
        doc: &doc,
        source_name,
    };
    let robot = doc.root_element();
    if robot.tag_name().name() != "robot" {
        return Err(cx.err(
            robot,
            format!(
                "the root element is <{}>, not <robot>",
                robot.tag_name().name()
            ),
        ));
    }
    let name = robot.attribute("name").unwrap_or("").to_string();
    let mut links = Vec::new();
    let mut joints = Vec::new();
    for node in robot.children().filter(|n| n.is_element()) {
        match node.tag_name().name() {
            "link" => {
                let link = cx.attr(node, "name")?.to_string();
                if links.contains(&link) {
                    return Err(cx.err(node, format!("link `{link}` is declared twice")));
                }
                links.push(link);
            }
            "joint" => joints.push(parse_joint(&cx, node)?),
            _ => {}
        }
    }
    let urdf = Urdf {
        name,
        links,
        joints,
    };
    check_tree(&cx, robot, &urdf)?;
    Ok(urdf)
}

fn parse_joint(cx: &Ctx<'_>, node: roxmltree::Node<'_, '_>) -> Result<UrdfJoint, UrdfError> {
    let name = cx.attr(node, "name")?.to_string();
    let kind = match cx.attr(node, "type")? {
        "revolute" => JointType::Revolute,
        "continuous" => JointType::Continuous,
        "prismatic" => JointType::Prismatic,
        "fixed" => JointType::Fixed,
        other => {
            return Err(cx.err(
                node,
                format!("joint `{name}`: type `{other}` is not supported (revolute, continuous, prismatic, fixed)"),
            ));
        }
    };
    if let Some(m) = child(node, "mimic") {
        return Err(cx.err(
            m,
            format!("joint `{name}`: <mimic> joints are not supported"),
        ));
    }
    let link_of = |tag: &str| -> Result<String, UrdfError> {
        let n = child(node, tag)
            .ok_or_else(|| cx.err(node, format!("joint `{name}` has no <{tag}>")))?;
        Ok(cx.attr(n, "link")?.to_string())
    };
    let parent = link_of("parent")?;
    let child_link = link_of("child")?;
    let origin = match child(node, "origin") {
        Some(o) => {
            let xyz = cx.floats(o, "xyz", [0.0; 3])?;
            let rpy = cx.floats(o, "rpy", [0.0; 3])?;
            Iso::new(rpy_to_quat(rpy), DVec3::from_array(xyz))
        }
        None => Iso::IDENTITY,
    };
    let axis = match child(node, "axis") {
        Some(a) => {
            let v = DVec3::from_array(cx.floats(a, "xyz", [1.0, 0.0, 0.0])?);
            if v.length() < 1e-9 {
                return Err(cx.err(a, format!("joint `{name}`: the axis is zero")));
            }
            v.normalize()
        }
        None => DVec3::X,
    };
    let limit = match child(node, "limit") {
        Some(l) => {
            let lower = cx.float(l, "lower")?.unwrap_or(0.0);
            let upper = cx.float(l, "upper")?.unwrap_or(0.0);
            if lower > upper {
                return Err(cx.err(
                    l,
                    format!("joint `{name}`: lower limit {lower} is above upper limit {upper}"),
                ));
            }
            Some(Limit {
                lower,
                upper,
                velocity: cx.float(l, "velocity")?.unwrap_or(f64::INFINITY),
                effort: cx.float(l, "effort")?.unwrap_or(f64::INFINITY),
            })
        }
        None => None,
    };
    if matches!(kind, JointType::Revolute | JointType::Prismatic) && limit.is_none() {
        return Err(cx.err(
            node,
            format!("joint `{name}`: a {kind:?} joint needs <limit>"),
        ));
    }
    Ok(UrdfJoint {
        name,
        kind,
        parent,
        child: child_link,
        origin,
        axis,
        limit,
        line: cx.doc.text_pos_at(node.range().start).row,
    })
}

fn check_tree(cx: &Ctx<'_>, robot: roxmltree::Node<'_, '_>, urdf: &Urdf) -> Result<(), UrdfError> {
    let joint_node = |i: usize| {
        robot
            .children()
            .filter(|n| n.is_element() && n.tag_name().name() == "joint")
            .nth(i)
    };
    let at = |i: usize, message: String| match joint_node(i) {
        Some(n) => cx.err(n, message),
        None => cx.err(robot, message),
    };
    let mut names: Vec<&str> = Vec::new();
    let mut children: Vec<&str> = Vec::new();
    for (i, j) in urdf.joints.iter().enumerate() {
        if names.contains(&j.name.as_str()) {
            return Err(at(i, format!("joint `{}` is declared twice", j.name)));
        }
        names.push(&j.name);
        for (role, link) in [("parent", &j.parent), ("child", &j.child)] {
            if !urdf.links.contains(link) {
                return Err(at(
                    i,
                    format!("joint `{}`: {role} link `{link}` is not declared", j.name),
                ));
            }
        }
        if children.contains(&j.child.as_str()) {
            return Err(at(
                i,
                format!(
                    "joint `{}`: link `{}` has two parent joints",
                    j.name, j.child
                ),
            ));
        }
        children.push(&j.child);
    }
    let roots: Vec<&String> = urdf
        .links
        .iter()
        .filter(|l| !children.contains(&l.as_str()))
        .collect();
    if roots.len() != 1 {
        return Err(cx.err(
            robot,
            format!(
                "a robot needs exactly one root link (a link that is no joint's child); found {}: {}",
                roots.len(),
                roots.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ),
        ));
    }
    Ok(())
}
